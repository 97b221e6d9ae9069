"""Does the PSIS check on a subsample speak for the whole session? (docs/verdict.md, RESULTS.md §4 round 8)

For each simulated session (both sensors; full, band, 45/60/90° caps; noise 0.3/1/3 %; 6 000, 20 000 and
60 000 readings; two seeds) at the point fit's mode: k̂ of :func:`bayescal.fitting.pointfit.laplace_pareto_k`
on every reading, and on evenly spaced subsamples of 4 096 readings weighted to stand for the whole (what
:func:`~bayescal.fitting.pointfit.laplace_check` runs), each at three draw seeds; and on 4 096 and 16 384
readings at their own weight (the rule before), at the first seed. It prints how often pass or fail agrees::

    .venv/bin/python -m benchmarks.psis_subsample              # the whole grid (about 25 minutes on 2 cores)
    .venv/bin/python -m benchmarks.psis_subsample --quick      # 6 000 readings, one seed, one noise
"""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np

COVERAGES = (("full", {}), ("band", {}), ("cap", {"cap_deg": 45}), ("cap", {"cap_deg": 60}), ("cap", {"cap_deg": 90}))
SEEDS = 3  # draw seeds of the PSIS check


def session_ks(sensor, coverage, options, noise, n, seed) -> dict | None:
    """``{"all": [k̂ per draw seed], "4096w": [...], "4096": [k̂], "16384": [k̂]}`` of one session (None when it
    cannot be calibrated, or its mode has no Laplace approximation)."""
    from bayescal.errors import CannotCalibrate
    from bayescal.fitting import geometric, pointfit
    from bayescal.fitting.sensor import check_structure
    from bayescal.posterior import priors, problem
    from bayescal.sim.sensor import simulate
    from bayescal.vocabulary import DEFAULT_MODEL

    s = simulate(sensor, n=n, noise=noise, coverage=coverage, seed=100 + seed, noise_in="raw", **options)
    gauge = DEFAULT_MODEL[sensor]
    pr = priors.resolve(priors.prior_for(sensor, None), s.readings, s.field)
    prob = problem.Problem.build(s.readings, s.field, gauge, pr, "gaussian")
    try:
        check_structure(s.readings)  # as bayescal.fit: a cloud with no ellipsoid is refused
        phi = pointfit._mode(prob, geometric.prior_arrays(priors.params(pr, gauge)), pr, screen=True)[0]
    except CannotCalibrate:
        return None
    cov = pointfit.checked_laplace(prob, phi)
    if cov is None:
        return None
    out = {"all": [pointfit.laplace_pareto_k(prob, phi, cov, k) for k in range(SEEDS)]}
    for rows, weighted in ((4096, True), (4096, False), (16384, False)):
        if n > rows:
            out[f"{rows}{'w' if weighted else ''}"] = [
                _finite(pointfit.subsample_pareto_k(prob, phi, rows, k, weighted)) for k in range(SEEDS if weighted else 1)]
    return out


def _finite(k):
    return float("inf") if k is None else k  # no Laplace approximation on the subsample: it fails


def summary(sessions: list) -> dict:
    """Agreement of pass/fail (k̂ ≤ 0.7) between the subsamples and every reading, and of every reading with itself
    at another draw seed; the median |Δk̂| at the same draws."""
    from bayescal.fitting.pointfit import PARETO_K_MAX as T

    def pairs(a, b, same):
        agree = total = 0
        for x in sessions:
            if a not in x or b not in x:
                continue
            for i, j in itertools.product(range(len(x[a])), range(len(x[b]))):
                if (i == j) != same or (a == b and i >= j):
                    continue
                total += 1
                agree += (x[a][i] > T) == (x[b][j] > T)
        return agree, total

    fails = [x for x in sessions if x["all"][0] > T]
    out = {"sessions": len(sessions), "full check fails (seed 0)": len(fails),
           "full vs full, another seed (agree, pairs)": pairs("all", "all", False),
           "4096 weighted vs full, same seed": pairs("4096w", "all", True),
           "4096 weighted vs full, another seed": pairs("4096w", "all", False),
           "median |dk| 4096 weighted vs full, same draws": float(np.median(
               [abs(x["4096w"][i] - x["all"][i]) for x in sessions if "4096w" in x for i in range(SEEDS)
                if np.isfinite(x["4096w"][i])] or [np.nan])),
           "median |dk| full, seed 0 vs seed 1": float(np.median([abs(x["all"][0] - x["all"][1]) for x in sessions]))}
    big = [x for x in fails if "16384" in x]  # above 16 384 readings: every subsample there
    out["full check fails above 16 384 readings"] = len(big)
    for key, label in (("16384", "16 384 at their own weight"), ("4096", "4 096 at their own weight"),
                       ("4096w", "4 096 weighted")):
        out[f"of those, passed by {label}"] = sum(1 for x in big if x[key][0] <= T)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.psis_subsample", description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="6 000 readings, one seed, 1 %% noise")
    p.add_argument("--json", default=None, metavar="PATH", help="also keep every session's k̂")
    args = p.parse_args(argv)
    rows, noises, seeds = ((6000,), (0.01,), (0,)) if args.quick else ((6000, 20000, 60000), (0.003, 0.01, 0.03), (0, 1))
    sessions = []
    for sensor, (coverage, options), noise, n, seed in itertools.product(("accel", "mag"), COVERAGES, noises, rows, seeds):
        ks = session_ks(sensor, coverage, options, noise, n, seed)
        if ks is not None:
            sessions.append({"case": [sensor, coverage, options.get("cap_deg"), noise, n, seed], **ks})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(sessions, f)
    for key, value in summary(sessions).items():
        print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
