"""Many sessions at once (``fit-many``): the batched Levenberg–Marquardt, the pass/fail limits and
the results table.

May import the base modules, ``readings`` and ``fitting``.
"""
