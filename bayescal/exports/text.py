"""Magneto's text layout and the calibration file itself, for ``bayescal export``."""

from __future__ import annotations

import json

import numpy as np


def magneto(cal) -> str:
    """The "combined bias" and "correction matrix" lines Magneto prints (its ``b`` and ``A⁻¹``):
    calibrated = A⁻¹ (raw − b), in the units of the field the fit was given."""
    if getattr(cal, "kind", "sensor") == "pair":
        return "\n".join(f"# {name}\n{magneto(c)}" for name, c in (("accelerometer", cal.accel),
                                                                 ("magnetometer", cal.mag)))
    rows = "\n".join("  " + "  ".join(f"{v: .6f}" for v in row) for row in np.asarray(cal.matrix))
    return (f"Combined bias (b):\n  {'  '.join(f'{v: .6f}' for v in cal.offset)}\n\n"
            f"Correction for combined scale factors, misalignments and soft iron (A^-1):\n{rows}\n"
            f"\n(norm of the calibrated field: {cal.field:g} {cal.field_unit or ''})\n".replace(" )", ")"))


def calibration_json(cal) -> str:
    """The calibration file itself (format version 2)."""
    return json.dumps(cal.to_json(), indent=2) + "\n"
