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


def row_norms(x) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of vectors of three (``x`` …×3), the same bits (its sum ``(x₀² + x₁²) + x₂²``,
    in its order) without its reduction over an axis of three: at 1 000 × 500 rows 4.1 against 10.8 ms."""
    return np.sqrt(row_squares(x))


def row_squares(x) -> np.ndarray:
    """``np.sum(x * x, axis=-1)`` of vectors of three (``x`` …×3), the same bits (``(x₀² + x₁²) + x₂²``, numpy's order
    over an axis of three), without the reduction: at 10⁵ rows 0.17 against 1.5 ms."""
    x = np.asarray(x, dtype=float)
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return x0 * x0 + x1 * x1 + x2 * x2


def column_means(x) -> np.ndarray:
    """``np.mean(x, axis=-2)`` of rows of three (``x`` …×n×3), the same bits, without numpy's reduction over rows of
    three (at 10⁵ rows 0.36 against 1.4 ms; 500 sessions × 500 rows 0.9 against 3.4 ms). Where each row's three
    numbers lie side by side numpy adds the rows one after another, as einsum does; otherwise (a column contiguous)
    numpy sums each column pairwise, and its own mean is taken."""
    x = np.asarray(x, dtype=float)
    if x.ndim < 2 or x.shape[-1] != 3 or x.strides[-1] != x.itemsize or x.shape[-2] == 0:
        return np.mean(x, axis=-2)
    return np.einsum("...ij->...j", x) / x.shape[-2]


def _eigh(h):
    h = np.asarray(h, dtype=float)
    return np.linalg.eigh(0.5 * (h + h.T))


def inverse_psd(h) -> np.ndarray:
    """Inverse of a symmetric PSD matrix; directions with no information (eigenvalues below 1e-14 of the
    largest) get infinite variance, and every entry they touch is infinite."""
    return inverse_psd_many(np.asarray(h, dtype=float)[None])[0]


def inverse_psd_many(h) -> np.ndarray:
    """:func:`inverse_psd` of each matrix of a stack (S, p, p): one LAPACK call a slice, so each is the same
    in any batch (the fleet fit's covariances are fit's to the bit)."""
    h = np.asarray(h, dtype=float)
    w, v = np.linalg.eigh(0.5 * (h + np.swapaxes(h, -1, -2)))
    top = w.max(axis=-1, keepdims=True)
    tiny = np.where(top > 0, top * 1e-14, 1.0)
    inv_w = np.where(w > tiny, 1.0 / np.where(w > tiny, w, 1.0), np.inf)
    with np.errstate(invalid="ignore"):
        out = (v * inv_w[:, None, :]) @ np.swapaxes(v, -1, -2)
    bad = ~np.isfinite(inv_w)
    for k in np.flatnonzero(bad.any(axis=-1)):
        touched = np.any(np.abs(v[k][:, bad[k]]) > 1e-8, axis=1)
        out[k, touched, :] = np.inf
        out[k, :, touched] = np.inf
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


GRAM_RCOND = 1e-10  # lstsq_many: an equilibrated Gram matrix less well conditioned than this goes to np.linalg.lstsq


def lstsq_many(design, y) -> np.ndarray:
    """Least squares ``argmin |D x − y|`` of each of a batch (``design`` B×n×k, ``y`` B×n): B×k.

    By the normal equations of the column-equilibrated design, with one step of iterative refinement:
    about 15× faster than a loop of ``np.linalg.lstsq`` (SVD) at 500×9, and as accurate for the
    well-conditioned designs of the closed-form starts (the refinement recovers the digits the normal
    equations give up). A design whose equilibrated Gram matrix has its eigenvalues further apart than
    :data:`GRAM_RCOND` (a column nearly constant or nearly a combination of others: readings on a
    plane), or is not finite, is solved by ``np.linalg.lstsq`` itself: its least-norm answer, NaN where
    that fails. Each session's numbers are the same in a batch of one as in any other batch (one
    LAPACK/BLAS call per slice).
    """
    raw = np.asarray(design, dtype=float)
    y = np.asarray(y, dtype=float)[..., None]
    rt = np.swapaxes(raw, 1, 2)
    gram = rt @ raw
    k = gram.shape[-1]
    norms = np.sqrt(gram[:, range(k), range(k)])  # B×k column norms
    inv = 1.0 / np.where(norms > 0, norms, 1.0)
    gram = gram * inv[:, :, None] * inv[:, None, :]  # of the equilibrated design D S⁻¹
    finite = np.all(np.isfinite(gram), axis=(1, 2))  # a non-finite slice must not stop the batch's eigvalsh
    w = np.linalg.eigvalsh(np.where(finite[:, None, None], gram, np.eye(k)))
    bad = ~finite | ~(w[:, 0] > GRAM_RCOND * w[:, -1])
    gram[bad] = np.eye(k)
    x = inv[..., None] * np.linalg.solve(gram, inv[..., None] * (rt @ y))
    x = x + inv[..., None] * np.linalg.solve(gram, inv[..., None] * (rt @ (y - raw @ x)))
    x = x[..., 0]
    for j in np.flatnonzero(bad):
        try:
            x[j] = np.linalg.lstsq(raw[j], y[j, :, 0], rcond=None)[0]
        except np.linalg.LinAlgError:  # the SVD did not converge (non-finite input): no answer, not an abort
            x[j] = np.nan
    return x
