"""The estimators compared, each ``readings, sensor, field -> Estimate``, plus the peers run out of process.

- ``paper``: the paper's OLS (eqs. 2–4), :func:`bayescal.fitting.ols.paper_ols` — diagonal ``A``, mean centre;
- ``algebraic``: the general 9-term quadric, :func:`bayescal.fitting.ols.algebraic_fit`;
- ``ls``: bayescal's default point fit, :func:`bayescal.fit` (the geometric-residual posterior mode,
  PSIS-checked Laplace errors; key ``ls`` kept so older ``results.json`` files still merge);
- ``posterior``: the posterior mean, ``bayescal.fit(..., samples=N)`` — only when
  :mod:`bayescal.posterior.sample` exists;
- ``mag_cal`` and ``ctef``: PyPI peers, in their own venv (:mod:`benchmarks.peers`).
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np

IN_PROCESS = ("paper", "algebraic", "ls", "posterior")
LABEL = {
    "paper": "paper OLS", "algebraic": "algebraic", "ls": "bayescal fit", "posterior": "posterior mean",
    "mag_cal": "circuitpython-mag-cal", "ctef": "ctef",
}


@dataclass
class Estimate:
    offset: np.ndarray | None = None
    matrix: np.ndarray | None = None
    seconds: float = float("nan")
    error: str = ""
    flagged: bool = False  # the tool itself warned: not converged, undetermined, held by the prior, or verdict redo
    extra: dict = dc_field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return (not self.error and self.offset is not None and np.all(np.isfinite(self.offset))
                and np.all(np.isfinite(self.matrix)))


def posterior_available() -> bool:
    return importlib.util.find_spec("bayescal.posterior.sample") is not None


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
        from bayescal.errors import CannotCalibrate

        # bayescal refusing to calibrate (a board that shows no ellipsoid) is a failure it flags itself
        return Estimate(seconds=time.perf_counter() - t, error=f"{type(e).__name__}: {e}"[:200],
                        flagged=isinstance(e, CannotCalibrate))
    est.seconds = time.perf_counter() - t
    return est


def _paper(r, sensor, field, samples):
    from bayescal.fitting import ols

    b, a = ols.paper_ols(r, field)
    return Estimate(b, a)


def _algebraic(r, sensor, field, samples):
    from bayescal.fitting import ols

    b, a = ols.algebraic_fit(r, field)
    return Estimate(b, a)


def _ls(r, sensor, field, samples):
    import bayescal

    cal = bayescal.fit(r, sensor=sensor, field=field)
    return Estimate(np.asarray(cal.offset), np.asarray(cal.matrix), flagged=warned(cal), extra={"cal": cal})


def warned(cal) -> bool:
    """bayescal itself warned about this calibration: not converged, undetermined or prior-held
    parameters, or the verdict ``redo`` (the CLI would have refused to write it)."""
    q = cal.quality
    return bool(not cal.converged or cal.undetermined or q.get("held_by_prior") or q.get("verdict") == "redo")


def _posterior(r, sensor, field, samples):
    import bayescal

    cal = fit_posterior(bayescal, r, sensor, field, samples)
    b, a = posterior_mean(cal)
    return Estimate(b, a, flagged=bool(not cal.converged or cal.undetermined), extra={"cal": cal})


def fit_posterior(bayescal, r, sensor, field, samples):
    """``bayescal.fit(..., samples=N)`` without the diagonal-model comparison (not needed for a point
    estimate) and without arviz's chain/draw shape warning on short runs."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Found chain dimension to be longer than draw dimension")
        return bayescal.fit(r, sensor=sensor, field=field, samples=samples, compare=False, progress=False)


def posterior_mean(cal) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, matrix)`` of the posterior mean, ``cal.posterior[key]["mean"]``
    (:mod:`bayescal.posterior.sample`; the calibration's own values stay the least-squares ones)."""
    post = cal.posterior
    return np.asarray(post["offset"]["mean"], dtype=float), np.asarray(post["matrix"]["mean"], dtype=float)


def posterior_interval(cal, key: str, prob: float = 0.90) -> tuple[np.ndarray, np.ndarray]:
    """Equal-tailed ``prob`` interval of ``key`` (offset, scale, misalignment) from the posterior draws
    (``cal.draws``, an ArviZ DataTree with dims chain, draw, …)."""
    draws = np.asarray(cal.draws["posterior"][key].values, dtype=float)
    flat = draws.reshape((-1,) + draws.shape[2:])
    lo, hi = np.quantile(flat, [(1 - prob) / 2, (1 + prob) / 2], axis=0)
    return lo, hi


_FITS = {"paper": _paper, "algebraic": _algebraic, "ls": _ls, "posterior": _posterior}


def from_peer(result: dict) -> Estimate:
    if "error" in result:
        return Estimate(error=result["error"], seconds=result.get("seconds") or float("nan"))
    return Estimate(result["offset"], result["matrix"], seconds=result["seconds"])
