"""Accelerometer–magnetometer alignment and dip (paper §4), and tilt-compensated heading.

At rest the calibrated accelerometer measures specific force ``a`` (up), the
calibrated magnetometer the field ``m``, each in its own frame. With ``R`` the
rotation from the magnetometer frame to the accelerometer frame and ``I`` the
dip (inclination, positive down),

    â_i · (R m̂_i) = −sin I        for every sample i,

whatever the board's orientation. :func:`align` estimates ``R`` and ``I`` by
least squares on this invariant: ``R = exp([δ]×) R₀`` with a rotation vector
``δ`` about the accelerometer axes, Levenberg–Marquardt (optimistix, float64),
and a Laplace covariance ``σ̂² (JᵀJ)⁻¹`` of ``(δ, I)``.

**What the invariant identifies.** It is one scalar per sample, against 4
unknowns, and it only involves the angle between the two vectors. Turning
``R m̂`` about ``â`` leaves it unchanged, so a rotation ``Q`` with
``âᵢᵀ Q vᵢ = âᵢᵀ vᵢ`` for every pair is invisible. If the ``âᵢ`` span many
directions, the only such ``Q`` is the identity (write ``âᵀ Z v`` constant
over ``(B u, B n)`` for all orientations ``B``: it forces ``Z ∝ 1``), so ``R``
(3 dof) and ``I`` are both determined. If the board stays near one attitude
(``âᵢ`` ≈ one direction, e.g. kept level and only turned in heading), the
rotation about that direction is *not* determined: it is exactly a constant
heading offset between the two sensors, indistinguishable from a declination
error. :func:`align` reports that as ``undetermined`` (the eigen-direction of
the covariance whose sd exceeds ``max_sd_deg``) instead of returning a number
that means nothing. The invariant also cannot tell the magnetometer's own
gauge rotation from ``R``: ``R`` is relative to whatever frame the
magnetometer calibration chose (the symmetric gauge), and ``R·A_m`` is the
magnetometer matrix in the accelerometer frame.

**Conditional on the calibrations.** :func:`align` takes the calibrated
vectors as exact, so its sds are those of ``R`` and ``I`` *given* the two
calibrations. They are honest only when the calibrations are good; a level
board (a cap of directions) is also the case where the two sensor fits run off,
and an alignment computed on calibrations that ran off is a precise answer to
the wrong question (17° off with a 1° sd). :func:`bayescal.pair.joint.fit_pair`
therefore carries the calibrations' uncertainty into the sds (the joint
Laplace covariance) and, when a calibration did not converge, reports every
component as undetermined (:func:`not_determined`). A dip whose sd exceeds
:data:`MAX_DIP_SD_DEG` is reported undetermined too.

The start comes from a linear solve: ``âᵀ W m̂ + c = 0`` is linear in
``(W, c)``; its least-squares null vector is ``λ(R, sin I)`` for rich data, and
the nearest rotation to ``W/λ`` (SVD) starts the fit, so a large ``R`` (axes
swapped between two chips) needs no guess. The fit is also started from the
identity and the better of the two kept.

Importing this module imports only numpy; jax and optimistix load in :func:`align`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np

from bayescal.errors import InputError, NotConverged
from bayescal.vocabulary import AXES

_COMPONENT = re.compile(r"^(rotation about the accelerometer (?:[xyz] axis|direction \([^)]*\))|dip)")
MAX_SD_DEG = 2.0  # a rotation direction with a larger sd is reported undetermined
MAX_DIP_SD_DEG = 2.0  # a dip with a larger sd is reported undetermined


# -- rotations (numpy) -----------------------------------------------------------------------


def rotation_from_vector(w) -> np.ndarray:
    """``exp([w]×)``: the rotation by ``|w|`` radians about ``w``; ``w`` (..., 3) gives (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    th2 = np.sum(w * w, axis=-1)[..., None, None]
    k = np.zeros(w.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = w[..., 2], -w[..., 1], w[..., 0]
    small = th2 < 1e-12
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th2))
    return np.eye(3) + a * k + b * (k @ k)


def rotation_vector(r) -> np.ndarray:
    """``log(R)`` as a rotation vector (radians), angle in ``[0, π]``."""
    r = np.asarray(r, dtype=float)
    c = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(c))
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    if th < 1e-6:
        return v
    if th < np.pi - 1e-4:
        return v * th / np.sin(th)
    # near π: the axis from R + I (its columns are multiples of the axis)
    b = (r + np.eye(3)) / 2.0
    axis = b[:, int(np.argmax(np.diag(b)))]
    axis = axis / np.linalg.norm(axis)
    if np.dot(v, axis) < 0:
        axis = -axis
    return axis * th


def rotation_vectors(r) -> np.ndarray:
    """:func:`rotation_vector` of many rotations ``r`` (..., 3, 3) at once, for angles well below 180°
    (posterior draws about a least-squares rotation)."""
    r = np.asarray(r, dtype=float)
    th = np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], axis=-1) / 2.0
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(th < 1e-6, 1.0, th / np.sin(th))
    return v * f[..., None]


def nearest_rotation(w) -> np.ndarray:
    """The rotation closest to ``w`` in Frobenius norm (SVD, det = +1)."""
    u, _, vt = np.linalg.svd(np.asarray(w, dtype=float))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return u @ np.diag([1.0, 1.0, d]) @ vt


def _unit_rows(x, name) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3:
        raise InputError(f"{name} must be an (n, 3) array, got shape {x.shape}")
    nrm = np.linalg.norm(x, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return x / nrm


# -- the result ------------------------------------------------------------------------------


@dataclass
class Alignment:
    """``R`` (magnetometer → accelerometer frame) and dip ``I``, with Laplace uncertainties.

    ``rotation_sd_deg`` are the sds of small rotations about the accelerometer's
    x, y, z axes (``R_true ≈ exp([ε]×) R``), ``cov`` the 4×4 covariance of
    ``(ε_x, ε_y, ε_z, I)`` in radians. ``rms_before`` is the RMS of the
    invariant with ``R = 1`` (and its best dip), ``rms_after`` with ``R, I``.
    """

    rotation: np.ndarray
    dip_deg: float
    dip_sd_deg: float
    rotation_sd_deg: np.ndarray
    cov: np.ndarray
    sigma: float
    rms_before: float
    rms_after: float
    n: int
    converged: bool = True
    steps: int = 0
    undetermined: list = dc_field(default_factory=list)
    method: str = ""  # "joint" (refined with both calibrations), "sequential", or "none" (a calibration ran off)
    rm_sd: np.ndarray | None = dc_field(default=None, repr=False)  # sd of R·A_m (the joint fit's covariance)
    sequential: dict | None = dc_field(default=None, repr=False)  # the invariant alone, given the calibrations

    @property
    def rotation_vector_deg(self) -> np.ndarray:
        return np.degrees(rotation_vector(self.rotation))

    @property
    def angle_deg(self) -> float:
        return float(np.linalg.norm(self.rotation_vector_deg))

    @property
    def determined(self) -> bool:
        return not self.undetermined

    @property
    def rotation_determined(self) -> bool:
        return not any(u.startswith("rotation") for u in self.undetermined)

    @property
    def dip_determined(self) -> bool:
        return not any(u.startswith("dip") for u in self.undetermined)

    @property
    def undetermined_components(self) -> list[str]:
        """Short names of what is undetermined: ``"rotation about z"``, ``"rotation about (+0.71, +0.71, +0.00)"``,
        ``"dip"`` (the messages in ``undetermined`` start with them)."""
        out = []
        for u in self.undetermined:
            m = _COMPONENT.match(u)
            name = (m.group(1) if m else u.split(":")[0]).replace("the accelerometer ", "")
            name = name.replace(" axis", "").replace("direction ", "")
            if name not in out:
                out.append(name)
        return out

    def residuals(self, a, m) -> np.ndarray:
        """The invariant ``â·(R m̂) + sin I`` for each row."""
        ah, mh = _unit_rows(a, "a"), _unit_rows(m, "m")
        return np.einsum("ni,ni->n", ah, mh @ self.rotation.T) + np.sin(np.radians(self.dip_deg))

    def to_json(self) -> dict:
        return {
            "rotation": self.rotation.tolist(),
            "rotation_vector_deg": self.rotation_vector_deg.tolist(),
            "rotation_sd_deg": [float(c) if np.isfinite(c) else None for c in self.rotation_sd_deg],
            "angle_deg": self.angle_deg,
            "dip_deg": self.dip_deg,
            "dip_sd_deg": self.dip_sd_deg if np.isfinite(self.dip_sd_deg) else None,  # null: undetermined
            "cov": [[float(c) if np.isfinite(c) else None for c in row] for row in np.asarray(self.cov)],
            "sigma": self.sigma,
            "rms_before": self.rms_before,
            "rms_after": self.rms_after,
            "n": self.n,
            "converged": self.converged,
            "steps": self.steps,
            "undetermined": list(self.undetermined),
            "undetermined_components": self.undetermined_components,
            **({"method": self.method} if self.method else {}),
            **({} if self.rm_sd is None else
               {"mag_matrix_in_accel_frame_sd": [[float(c) if np.isfinite(c) else None for c in row]
                                                 for row in np.asarray(self.rm_sd)]}),
            **({} if self.sequential is None else {"sequential": self.sequential}),
        }

    @classmethod
    def from_json(cls, d: dict) -> "Alignment":
        try:
            rot = np.asarray(d["rotation"], dtype=float)
            cov = np.array([[np.inf if c is None else c for c in row] for row in d["cov"]], dtype=float)
            sd = np.array([np.inf if c is None else c for c in d["rotation_sd_deg"]], dtype=float)
            if rot.shape != (3, 3) or cov.shape != (4, 4) or sd.shape != (3,):
                raise ValueError("shapes")
            if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
                raise ValueError("rotation is not a rotation")
            return cls(
                rotation=rot, dip_deg=float(d["dip_deg"]),
                dip_sd_deg=np.inf if d["dip_sd_deg"] is None else float(d["dip_sd_deg"]), rotation_sd_deg=sd,
                cov=cov, sigma=float(d["sigma"]), rms_before=float(d["rms_before"]), rms_after=float(d["rms_after"]),
                n=int(d["n"]), converged=bool(d.get("converged", True)), steps=int(d.get("steps", 0)),
                undetermined=list(d.get("undetermined", [])), method=str(d.get("method", "")),
                rm_sd=None if d.get("mag_matrix_in_accel_frame_sd") is None else np.array(
                    [[np.inf if c is None else c for c in row] for row in d["mag_matrix_in_accel_frame_sd"]],
                    dtype=float),
                sequential=d.get("sequential"),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"bad alignment in calibration file ({e})") from None

    def summary(self) -> str:
        rv, sd = self.rotation_vector_deg, self.rotation_sd_deg
        rot_sd = " ".join(f"{v:.3f}" if np.isfinite(v) else "unknown" for v in sd)
        dip = (f"dip {self.dip_deg:.3f} ± {self.dip_sd_deg:.3f} deg" if np.isfinite(self.dip_sd_deg)
               else f"dip {self.dip_deg:.3f} deg, sd unknown")
        lines = [
            f"alignment magnetometer -> accelerometer: {self.angle_deg:.3f} deg "
            f"(rotation vector {rv[0]:+.3f} {rv[1]:+.3f} {rv[2]:+.3f} deg, sd {rot_sd})",
            f"{dip} from {self.n} paired samples" + ("" if self.dip_determined else " (NOT DETERMINED)"),
            f"invariant residual RMS {self.rms_before:.5f} before alignment, {self.rms_after:.5f} after",
        ]
        if not (self.rotation_determined and self.dip_determined):
            parts = [*(["the rotation"] if not self.rotation_determined else []), *(["the dip"] if not self.dip_determined else [])]
            lines.append(f"WARNING: {' and '.join(parts)} {'are' if len(parts) > 1 else 'is'} not determined by these "
                         "data: do not use the numbers above (headings from this calibration are unreliable)")
        for u in self.undetermined:
            lines.append(f"undetermined: {u}")
        return "\n".join(lines)


# -- the fit ---------------------------------------------------------------------------------


def _linear_start(ah, mh):
    """``(R₀, sin I₀)`` from the null vector of ``[â ⊗ m̂, 1]``."""
    _, _, vt = np.linalg.svd(_design(ah, mh), full_matrices=False)
    v = vt[-1]
    w, c = v[:9].reshape(3, 3), v[9]
    if np.linalg.det(w) < 0:
        w, c = -w, -c
    s = np.linalg.svd(w, compute_uv=False)
    lam = float(np.mean(s))
    if not np.isfinite(lam) or lam <= 0:
        return np.eye(3), float(np.clip(-np.mean(np.einsum("ni,ni->n", ah, mh)), -1, 1))
    return nearest_rotation(w / lam), float(np.clip(c / lam, -1.0, 1.0))


def _jax_solver():
    import jax
    import jax.numpy as jnp
    import optimistix as optx

    jax.config.update("jax_enable_x64", True)

    expm = rotation_from_vector_jax

    # The cost Σ (âᵢᵀ R m̂ᵢ + sin I)² = |X x|² with X = [âᵢ ⊗ m̂ᵢ, 1] and x = [vec R, sin I]
    # equals |U x|² for the 10×10 triangular factor U of X (X = QU). Solving on U makes the
    # jitted problem independent of n: one compilation serves every session.
    def fn(y, args):
        u, r0 = args
        r = expm(y[:3]) @ r0
        return u @ jnp.concatenate([jnp.ravel(r), jnp.sin(y[3:4])])

    @jax.jit
    def solve(y0, u, r0):
        solver = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-14)
        sol = optx.least_squares(fn, solver, y0, args=(u, r0), max_steps=200, throw=False)
        e = fn(sol.value, (u, r0))
        ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(sol.value))
        return sol.value, ok, sol.stats["num_steps"], jnp.sum(e * e)

    return solve


_SOLVER = None


def _design(ah, mh) -> np.ndarray:
    return np.hstack([np.einsum("ni,nj->nij", ah, mh).reshape(len(ah), 9), np.ones((len(ah), 1))])


def _solve(y0, u, r0):
    global _SOLVER
    if _SOLVER is None:
        _SOLVER = _jax_solver()
    import jax.numpy as jnp

    y, ok, steps, cost = _SOLVER(jnp.asarray(y0), jnp.asarray(u), jnp.asarray(r0))
    return np.asarray(y), bool(ok), int(steps), float(cost)


def _describe_axis(v) -> str:
    v = v / np.linalg.norm(v)
    k = int(np.argmax(np.abs(v)))
    if abs(v[k]) > 0.95:
        return f"the accelerometer {AXES[k]} axis"
    return "the accelerometer direction (" + ", ".join(f"{c:+.2f}" for c in v) + ")"


def rotation_undetermined(cov_r, max_sd_deg: float = MAX_SD_DEG) -> list[str]:
    """Messages for the eigen-directions of a rotation covariance (rad²) whose sd exceeds ``max_sd_deg``."""
    cov_r = np.asarray(cov_r, dtype=float)
    wr, qr = np.linalg.eigh(np.where(np.isfinite(cov_r), cov_r, 0.0))
    out = []
    for k in range(3):
        sd_k = float(np.degrees(np.sqrt(max(wr[k], 0.0))))
        if sd_k > max_sd_deg:
            out.append(
                f"rotation about {_describe_axis(qr[:, k])} (sd {sd_k:.1f} deg): the accelerometer directions "
                "span too little; tilt the board through more orientations (onto its sides and ends)"
            )
    return out


def dip_undetermined(dip_sd_deg, max_sd_deg: float = MAX_DIP_SD_DEG) -> list[str]:
    """A message when the dip's sd (degrees) exceeds ``max_sd_deg`` (or is unknown), else nothing."""
    sd = float(dip_sd_deg)
    if np.isfinite(sd) and sd <= max_sd_deg:
        return []
    return [f"dip ({f'sd {sd:.1f} deg' if np.isfinite(sd) else 'sd unknown'}): the data do not pin down the angle between gravity and the field; "
            "record poses over more of the sphere (turn the board onto its sides and ends)"]


def alignment_undetermined(cov, max_sd_deg: float = MAX_SD_DEG, max_dip_sd_deg: float = MAX_DIP_SD_DEG) -> list[str]:
    """Messages for the rotation directions and the dip of a 4×4 ``(ε, I)`` covariance (rad²) that are undetermined."""
    cov = np.asarray(cov, dtype=float)
    cov_r = cov[:3, :3]
    unknown = ~np.isfinite(np.diag(cov_r))  # no information at all (infinite variance)
    out = [f"rotation about the accelerometer {AXES[k]} axis (not constrained at all): the data say nothing about it; "
           "record poses over more of the sphere (turn the board onto its sides and ends)" for k in np.flatnonzero(unknown)]
    known = np.flatnonzero(~unknown)
    if known.size:
        sub = np.zeros((3, 3))
        sub[np.ix_(known, known)] = cov_r[np.ix_(known, known)]
        out += rotation_undetermined(sub, max_sd_deg)
    return out + dip_undetermined(np.degrees(np.sqrt(cov[3, 3])) if cov[3, 3] >= 0 else np.inf, max_dip_sd_deg)


def not_determined(al: "Alignment", reason: str, advice: str = "") -> "Alignment":
    """``al`` with every component reported undetermined for ``reason`` and every sd unknown (infinite).

    For an alignment computed on calibrations that did not converge: its own
    Laplace sd is conditional on them and says nothing about the truth.
    ``advice`` (what to record instead) ends the last message.
    """
    import dataclasses

    msgs = [f"rotation about the accelerometer {ax} axis: not determined ({reason})" for ax in AXES]
    msgs.append(f"dip: not determined ({reason})" + (f"; {advice}" if advice else ""))
    return dataclasses.replace(al, rotation_sd_deg=np.full(3, np.inf), dip_sd_deg=np.inf, cov=np.full((4, 4), np.inf),
                               undetermined=msgs, rm_sd=np.full((3, 3), np.inf))


def _laplace(ah, mh, rot, dip, max_sd_deg):
    """Covariance of ``(ε, I)`` (left perturbation ``exp([ε]×) R``), σ̂², residuals, undetermined directions.

    ``∂/∂ε âᵀ exp([ε]×) v = (v × â)·ε`` at ``ε = 0``. A direction the data does not
    constrain at all gets an infinite variance.
    """
    n = len(ah)
    v = mh @ rot.T
    e = np.einsum("ni,ni->n", ah, v) + np.sin(dip)
    jac = np.hstack([np.cross(v, ah), np.full((n, 1), np.cos(dip))])
    sigma2 = float(e @ e) / max(n - 4, 1)
    w, q = np.linalg.eigh(jac.T @ jac)
    null = w <= 1e-12 * max(float(w.max()), 1e-300)
    cov = (q[:, ~null] * (sigma2 / w[~null])) @ q[:, ~null].T
    for k in np.flatnonzero(null):
        cov[np.abs(q[:, k]) > 1e-6, np.abs(q[:, k]) > 1e-6] = np.inf
    undetermined = rotation_undetermined(cov[:3, :3], max_sd_deg)
    undetermined += dip_undetermined(np.degrees(np.sqrt(cov[3, 3])))
    for k in np.flatnonzero(null):
        if np.linalg.norm(q[:3, k]) > 0.5:
            undetermined.append(
                f"rotation about {_describe_axis(q[:3, k])} (not constrained at all): the board was never tilted; "
                "record poses with it turned onto its sides and ends"
            )
    return cov, sigma2, e, undetermined


def align(a, m, max_sd_deg: float = MAX_SD_DEG, rotation0=None) -> Alignment:
    """Estimate ``R`` (magnetometer → accelerometer frame) and the dip from paired calibrated vectors.

    ``a``: calibrated specific force (n×3, up at rest), ``m``: calibrated field
    (n×3, magnetometer frame); only directions matter. Rows with a non-finite or
    zero vector are dropped. ``rotation0``: an extra start (3×3).
    """
    ah, mh = _unit_rows(a, "a"), _unit_rows(m, "m")
    if ah.shape != mh.shape:
        raise InputError(f"a and m must pair row by row: {len(ah)} accelerometer rows, {len(mh)} magnetometer rows")
    ok = np.all(np.isfinite(ah), axis=1) & np.all(np.isfinite(mh), axis=1)
    ah, mh = ah[ok], mh[ok]
    n = len(ah)
    if n < 10:
        raise InputError(f"only {n} usable paired samples for the alignment", hint="record at least 10 (better 100+) static poses")

    dots = np.einsum("ni,ni->n", ah, mh)
    rms_before = float(np.sqrt(np.mean((dots - dots.mean()) ** 2)))

    u = np.linalg.qr(_design(ah, mh), mode="r")
    starts = [_linear_start(ah, mh), (np.eye(3), float(np.clip(-dots.mean(), -1, 1)))]
    if rotation0 is not None:
        starts.append((nearest_rotation(rotation0), float(np.clip(-dots.mean(), -1, 1))))
    best = None
    for r0, s0 in starts:
        y0 = np.array([0.0, 0.0, 0.0, np.arcsin(np.clip(s0, -0.999999, 0.999999))])
        y, conv, steps, cost = _solve(y0, u, r0)
        if not np.all(np.isfinite(y)):
            continue
        if best is None or cost < best[3] - 1e-15:
            best = (rotation_from_vector(y[:3]) @ r0, y[3], conv, cost, steps)
    if best is None:
        raise NotConverged("the alignment fit failed from every start; check that the rows pair up")
    rot, dip, conv, cost, steps = best
    dip = float(np.arctan2(np.sin(dip), abs(np.cos(dip))))  # keep I in [-90°, 90°]

    cov, sigma2, e, undetermined = _laplace(ah, mh, rot, dip, max_sd_deg)
    rot_sd = np.degrees(np.sqrt(np.clip(np.diag(cov)[:3], 0, None)))
    dip_sd = float(np.degrees(np.sqrt(max(cov[3, 3], 0.0))))
    return Alignment(
        rotation=rot,
        dip_deg=float(np.degrees(dip)),
        dip_sd_deg=dip_sd,
        rotation_sd_deg=rot_sd,
        cov=cov,
        sigma=float(np.sqrt(sigma2)),
        rms_before=rms_before,
        rms_after=float(np.sqrt(np.mean(e * e))),
        n=n,
        converged=conv,
        steps=steps,
        undetermined=undetermined,
    )


# -- heading ---------------------------------------------------------------------------------


def heading(a, m, declination_deg: float = 0.0) -> np.ndarray:
    """Tilt-compensated heading of the accelerometer x axis, degrees in ``[0, 360)``.

    ``a``: calibrated specific force (up at rest), ``m``: calibrated field, both
    in the accelerometer frame (rotate the magnetometer by ``R`` first), (n×3) or
    one 3-vector. Clockwise from magnetic north seen from above; with
    ``declination_deg`` (east positive) from true north. Only directions matter.
    A row whose x axis points straight up or down, or whose field is vertical,
    has no heading and gives NaN.
    """
    a = np.asarray(a, dtype=float)
    m = np.asarray(m, dtype=float)
    one = a.ndim == 1
    a, m = np.atleast_2d(a), np.atleast_2d(m)
    if a.shape != m.shape or a.shape[1] != 3:
        raise InputError(f"accelerometer and magnetometer rows must pair as (n, 3): got {a.shape} and {m.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        down = -a / np.linalg.norm(a, axis=1, keepdims=True)
        east = np.cross(down, m)
        east /= np.linalg.norm(east, axis=1, keepdims=True)
        north = np.cross(east, down)
        h = np.degrees(np.arctan2(east[:, 0], north[:, 0]))
        bad = np.hypot(east[:, 0], north[:, 0]) < 1e-9
    h = np.mod(h + declination_deg, 360.0)
    h = np.where(h >= 360.0, h - 360.0, h)
    h = np.where(bad, np.nan, h)
    return h[0] if one else h


def heading_error(h, h_true) -> np.ndarray:
    """Signed heading difference wrapped into ``[-180, 180)`` degrees."""
    return np.mod(np.asarray(h) - np.asarray(h_true) + 180.0, 360.0) - 180.0


def rotation_from_vector_jax(w):
    """:func:`rotation_from_vector` in JAX, traceable and smooth at 0 (for the jitted alignment fits)."""
    import jax.numpy as jnp

    th2 = jnp.dot(w, w)
    small = th2 < 1e-12
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    k = jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    return jnp.eye(3) + a * k + b * (k @ k)
