"""The estimators compared, each ``readings, sensor, field -> Estimate``, plus the peers run out of process.

- ``paper``: the paper's OLS (eqs. 2–4), :func:`bayescal.ols.paper_ols` — diagonal ``A``, mean centre;
- ``algebraic``: the general 9-term quadric, :func:`bayescal.ols.algebraic_fit`;
- ``ls``: bayescal's least squares, :func:`bayescal.fit` (multi-start LM, Laplace errors);
- ``posterior``: the posterior mean, ``bayescal.fit(..., samples=N)`` — only when
  :mod:`bayescal.posterior` exists;
- ``mag_cal`` and ``ctef``: PyPI peers, in their own venv (:mod:`benchmarks.peers`).
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass, field as dc_field

import numpy as np

IN_PROCESS = ("paper", "algebraic", "ls", "posterior")
LABEL = {
    "paper": "paper OLS", "algebraic": "algebraic", "ls": "bayescal LS", "posterior": "posterior mean",
    "mag_cal": "circuitpython-mag-cal", "ctef": "ctef",
}


@dataclass
class Estimate:
    offset: np.ndarray | None = None
    matrix: np.ndarray | None = None
    seconds: float = float("nan")
    error: str = ""
    flagged: bool = False  # the tool itself said "not converged" or named undetermined parameters
    extra: dict = dc_field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return (not self.error and self.offset is not None and np.all(np.isfinite(self.offset))
                and np.all(np.isfinite(self.matrix)))


def posterior_available() -> bool:
    return importlib.util.find_spec("bayescal.posterior") is not None


def names(peers: bool = True) -> list[str]:
    """The estimators this run can use, in table order."""
    out = ["paper", "algebraic", "ls"]
    if posterior_available():
        out.append("posterior")
    if peers:
        out += ["mag_cal", "ctef"]
    return out


def run(name: str, readings, sensor: str, field: float = 1.0, samples: int = 500) -> Estimate:
    """One in-process estimator on one session; an exception becomes ``Estimate(error=...)``."""
    t = time.perf_counter()
    try:
        est = _FITS[name](np.asarray(readings, dtype=float), sensor, field, samples)
    except Exception as e:  # a failing estimator is a result of the benchmark
        return Estimate(seconds=time.perf_counter() - t, error=f"{type(e).__name__}: {e}"[:200])
    est.seconds = time.perf_counter() - t
    return est


def _paper(r, sensor, field, samples):
    from bayescal import ols

    b, a = ols.paper_ols(r, field)
    return Estimate(b, a)


def _algebraic(r, sensor, field, samples):
    from bayescal import ols

    b, a = ols.algebraic_fit(r, field)
    return Estimate(b, a)


def _ls(r, sensor, field, samples):
    import bayescal

    cal = bayescal.fit(r, sensor=sensor, field=field)
    return Estimate(np.asarray(cal.offset), np.asarray(cal.matrix), flagged=bool(not cal.converged or cal.undetermined),
                    extra={"cal": cal})


def _posterior(r, sensor, field, samples):
    import bayescal

    cal = bayescal.fit(r, sensor=sensor, field=field, samples=samples)
    b, a = posterior_mean(cal)
    return Estimate(b, a, flagged=bool(not cal.converged or cal.undetermined), extra={"cal": cal})


def posterior_mean(cal) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, matrix)`` of the posterior mean: from ``cal.extra["posterior"]["mean"]`` when the
    posterior module records it there, else the calibration's own values (filled in place)."""
    post = (cal.extra or {}).get("posterior") or {}
    mean = post.get("mean") if isinstance(post, dict) else None
    if isinstance(mean, dict) and "offset" in mean and "matrix" in mean:
        return np.asarray(mean["offset"], dtype=float), np.asarray(mean["matrix"], dtype=float)
    return np.asarray(cal.offset, dtype=float), np.asarray(cal.matrix, dtype=float)


_FITS = {"paper": _paper, "algebraic": _algebraic, "ls": _ls, "posterior": _posterior}


def from_peer(result: dict) -> Estimate:
    if "error" in result:
        return Estimate(error=result["error"], seconds=result.get("seconds") or float("nan"))
    return Estimate(result["offset"], result["matrix"], seconds=result["seconds"])
