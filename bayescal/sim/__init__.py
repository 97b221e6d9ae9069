"""Simulated sessions with known truth: one sensor (``sensor``) and a board's pair (``pair``).

May import the base modules and :mod:`bayescal.pair.align` (rotations).
"""
