"""Readings in: file formats, the column vocabulary, cleaning, sphere coverage, static-pose detection
and the MotionCal coverage metrics.

Owns everything between a user's file (or array) and the clean (n, 3) rows a fit uses. May import
the base modules (vocabulary, errors, model); nothing above.
"""
