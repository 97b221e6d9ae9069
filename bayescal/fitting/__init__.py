"""One sensor's calibration: the closed-form starts (``ols``), the least-squares and geometric
solvers (``nlls``, ``geometric``), the posterior-mode point fit (``pointfit``), ``bayescal.fit``
itself (``sensor``), its quality figures, its verdict and the heading-error bound.

``ols``, ``nlls`` and ``geometric`` sit below :mod:`bayescal.posterior` (the posterior starts from
them); ``pointfit``, ``sensor`` and ``verdict`` sit above it. May import the base modules,
``readings`` and ``posterior``; never ``pair``, ``fleet``, ``device`` or ``cli``.
"""
