"""Talking to a board: the serial capture and its line parser (``capture``), the board emulator on a
pseudo-terminal (``emulator``) and MotionCal's calibration packet (``motioncal_packet``).

May import the base modules, ``readings`` and ``sim``.
"""
