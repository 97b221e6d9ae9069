"""Inverses of symmetric positive semi-definite matrices (Hessians, information matrices), in one place.

Three answers to "what is the variance along a direction the data do not inform?":

- :func:`inverse_psd`: infinite, and so is every parameter that direction touches (least squares:
  an undetermined parameter must say so);
- :func:`pinv_psd`: zero (the pseudo-inverse: the prior's share of a precision);
- :func:`floored_inverse`: large but finite (the Laplace covariance a sampler starts from);

and :func:`positive_definite_inverse`, which has no answer: ``None`` unless every direction is informed.
Every input is symmetrised first.
"""

from __future__ import annotations

import numpy as np


def _eigh(h):
    h = np.asarray(h, dtype=float)
    return np.linalg.eigh(0.5 * (h + h.T))


def inverse_psd(h) -> np.ndarray:
    """Inverse of a symmetric PSD matrix; directions with no information (eigenvalues below 1e-14 of the
    largest) get infinite variance, and every entry they touch is infinite."""
    w, v = _eigh(h)
    tiny = w.max() * 1e-14 if w.max() > 0 else 1.0
    inv_w = np.where(w > tiny, 1.0 / np.where(w > tiny, w, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        out = (v * inv_w) @ v.T
    bad = ~np.isfinite(inv_w)
    if bad.any():
        touched = np.any(np.abs(v[:, bad]) > 1e-8, axis=1)
        out[touched, :] = np.inf
        out[:, touched] = np.inf
        out[np.ix_(touched, touched)] = np.inf
    return out


def pinv_psd(h, rel: float = 1e-14) -> np.ndarray:
    """Pseudo-inverse: eigenvalues below ``rel`` of the largest dropped (zero variance along them)."""
    w, v = _eigh(h)
    w = np.where(w > max(w.max(), 1e-300) * rel, w, np.inf)
    return (v / w) @ v.T


def floored_inverse(h, rel: float = 1e-12) -> np.ndarray:
    """Inverse with the eigenvalues floored at ``rel`` of the largest (or of 1): finite everywhere."""
    w, v = _eigh(h)
    floor = max(w.max(), 1.0) * rel
    return (v / np.where(w > floor, w, floor)) @ v.T


def positive_definite_inverse(h) -> np.ndarray | None:
    """The inverse when ``h`` is positive definite, else None."""
    w, v = _eigh(h)
    if not w.min() > 0:
        return None
    return (v / w) @ v.T
