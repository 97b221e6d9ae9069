"""An accelerometer and a magnetometer of one board, calibrated together: the alignment and dip
(``align``), the joint fit (``joint``) and its posterior (``posterior``).

May import the base modules, ``readings``, ``fitting`` and ``posterior``.
"""
