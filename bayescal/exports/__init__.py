"""Calibrations written for the firmware that loads them: a C header, Magneto's layout, the file itself.

Imports the results layer (:mod:`bayescal.calibration`) and the base; nothing heavy (no jax).
"""
