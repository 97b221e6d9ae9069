"""The four speed ratios of issue 16, each measured side by side in one run (warm: compiled, cache filled).

1. ``bayescal fit F --samples N`` on a magnetometer file, against ``python -c "import jax, optimistix"``.
2. ``bayescal.fit`` on 10⁵ accelerometer rows (everything it does), against one
   ``scipy.optimize.least_squares(method="lm")`` with the analytic Jacobian, from the data-mean start
   (centre the mean, every scale the RMS radius, no misalignment): the ten lines a user would write.
3. ``bayescal.fit_many`` of sessions × rows, against a Python loop of that same scipy solve.
4. ``bayescal fit F`` on a 10 000-row accelerometer file, against the same import floor.

The four alone (the ``speed`` section of :mod:`benchmarks.run` runs them too, with the point-fit tables)::

    .venv/bin/python -m benchmarks.speed_goals               # print the ratios, the profiles and the load
    .venv/bin/python -m benchmarks.speed_goals --write       # and put them into benchmarks/RESULTS.md (§4)
    .venv/bin/python -m benchmarks.speed_goals --json F      # and keep the figures
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import Config, cpu_model
from .speed import _cli, _time_cmd, scipy_fit


def scipy_one_start(r) -> np.ndarray:
    """The user's ten lines: triangular radial least squares by scipy's LM from the data-mean start."""
    mu = r.mean(axis=0)
    k = float(np.sqrt(np.mean(np.sum((r - mu) ** 2, axis=1))))
    th0 = np.concatenate([mu, [k, k, k], [0.0, 0.0, 0.0]])
    return scipy_fit(th0, r, "lm", tol=None)[0]


# where the time goes: (label, module path suffix, function name), cumulative seconds under cProfile
FIT_PARTS = (
    ("cleaning", "readings/clean.py", "clean"),
    ("closed-form starts and their LM solves (on 16 384 rows)", "fitting/pointfit.py", "_solved_starts"),
    ("LM rounds (all)", "fitting/pointfit.py", "_lm_rounds"),
    ("chord steps on every row (value and gradient)", "fitting/pointfit.py", "chord"),
    ("Newton to the exact mode (Hessians; the subsamples' too)", "posterior/problem.py", "find_mode"),
    ("PSIS check (its subsample's mode included)", "fitting/pointfit.py", "laplace_check"),
    ("real-data checks", "posterior/problem.py", "check_dependence"),
    ("prior share", "posterior/summary.py", "prior_share"),
    ("quality report (coverage, residuals)", "fitting/quality.py", "report"),
    ("sample-to-sample noise", "fitting/verdict.py", "sample_noise"),
    ("MotionCal's figures", "readings/motioncal_metrics.py", "metrics"),
    ("verdict, heading bound", "fitting/sensor.py", "add_verdict"),
)
FLEET_PARTS = (
    ("preparation (clean, normalise)", "fleet/tray.py", "_prepare"),
    ("closed-form starts and sphere fits, batched", "fleet/tray.py", "_add_starts"),
    ("cleaning, stacked", "readings/clean.py", "clean_many"),
    ("multi-start LM (batch_lm, re-batched rounds, stragglers by optimistix)", "fleet/tray.py", "_solve_starts"),
    ("the rest: choice, polish, Laplace, delta method, quality, Calibration objects", "fleet/tray.py", "_finish"),
    ("quality reports, batched", "fitting/quality.py", "reports"),
    ("session coverage, batched", "readings/sphere_coverage.py", "session_bins_many"),
    ("Calibration objects", "fitting/sensor.py", "calibration_from"),
)
SAMPLE_PARTS = (
    ("point fit", "fitting/sensor.py", "_fit_geometric"),
    ("posterior sampling, all of it", "posterior/sample.py", "sample"),
    ("emcee runs (both models)", "posterior/problem.py", "run_emcee"),
    ("the kept chain, run in blocks to the target ESS (emcee and the checks)", "posterior/sampler.py", "_run_to_ess"),
    ("ess_bulk and r_hat, in the checks and the file's summary (numpy)", "posterior/diagnostics.py", "diagnose"),
    ("the file's summary: mean, sd, HDI, ess_bulk, r_hat (numpy)", "posterior/summary.py", "summarise"),
    ("diagonal model and PSIS-LOO", "posterior/significance.py", "compare_diagonal"),
)


def profile(fn, parts) -> dict:
    """``{"total": s, label: cumulative s}`` of one call of ``fn`` under cProfile."""
    import cProfile
    import pstats

    pr = cProfile.Profile()
    t = time.perf_counter()
    pr.enable()
    fn()
    pr.disable()
    total = time.perf_counter() - t
    stats = pstats.Stats(pr).stats
    out = {"total": total}
    for label, path, name in parts:
        out[label] = sum(v[3] for (f, _, n), v in stats.items() if f.endswith(path) and n == name)
    return out


def _one_thread(fn):
    """``fn()`` with the tray on one thread (``tray.THREADS = 1``: one pipeline, its batches in turn): cProfile sees
    only the thread that calls it, and fit_many's pipelines are threads."""
    from bayescal.fleet import tray

    threads = tray.THREADS
    tray.THREADS = 1
    try:
        return fn()
    finally:
        tray.THREADS = threads


def _figures_in_line(fn):
    """``fn()`` with a fit's figures computed in line (``sensor.OVERLAP_ROWS`` above any session), not on the worker
    thread beside its last steps: cProfile charges a thread's time to whatever the other is in (under it the
    10⁵-row fit showed its prior share at 0.05 s, 2 ms without), so the profile is of the work, in one thread."""
    from bayescal.fitting import sensor

    rows = sensor.OVERLAP_ROWS
    sensor.OVERLAP_ROWS = 1 << 62
    try:
        return fn()
    finally:
        sensor.OVERLAP_ROWS = rows


def interleaved(fn, ref, repeats: int):
    """``((best s of fn, its result), (best s of ref, its result), median of the per-repeat ratios fn / ref)``,
    the two timed in turns: a change of the shared machine's load reaches both."""
    import jax

    times, refs, out, out_ref = [], [], None, None
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
        t = time.perf_counter()
        out_ref = ref()
        refs.append(time.perf_counter() - t)
    return (min(times), out), (min(refs), out_ref), statistics.median(a / b for a, b in zip(times, refs))


def _paired(cmd, env, reps) -> tuple[float, float]:
    """Medians of ``cmd`` and of the floor (``python -c "import jax, optimistix"``), timed in turns: a change in
    the shared machine's load during the run reaches both sides of the ratio."""
    floor_cmd = [sys.executable, "-c", "import jax, optimistix"]
    pairs = [(_time_cmd(floor_cmd, env, 1)[0], _time_cmd(cmd, env, 1)[0]) for _ in range(reps)]
    return statistics.median(c for _, c in pairs), statistics.median(f for f, _ in pairs)


def run(config: Config) -> dict:
    import bayescal
    from bayescal.sim import sensor as simulate

    out = {}
    reps = max(1, config.cli_repeats)
    with tempfile.TemporaryDirectory(prefix="bayescal-goals-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ)  # the user's compilation cache (filled by the first run of each command below)
        mag = simulate.simulate("mag", n=config.goal_mag_rows, noise=0.01, seed=11).to_csv(tmp / "mag.csv")
        cmd = _cli() + ["fit", str(mag), "--samples", str(config.goal_samples), "--out", str(tmp / "m.json")]
        _time_cmd(cmd, env, 1)  # fills the caches
        seconds, floor = _paired(cmd, env, reps)
        out["samples"] = {"rows": config.goal_mag_rows, "samples": config.goal_samples, "seconds": seconds,
                          "floor_s": floor}
        acc = simulate.simulate("accel", n=config.cli_rows, noise=0.01, seed=5).to_csv(tmp / "acc.csv")
        cmd = _cli() + ["fit", str(acc), "--out", str(tmp / "a.json")]
        _time_cmd(cmd, env, 1)
        seconds, floor = _paired(cmd, env, reps)
        out["cli"] = {"rows": config.cli_rows, "seconds": seconds, "floor_s": floor}
    r = simulate.simulate("accel", n=config.goal_rows, noise=0.01, seed=3, noise_in="raw").readings
    bayescal.fit(r, sensor="accel")  # compiled for this shape
    (t_fit, cal), (t_sp, th), paired = interleaved(lambda: bayescal.fit(r, sensor="accel"), lambda: scipy_one_start(r),
                                                   config.speed_repeats)
    out["fit"] = {"rows": config.goal_rows, "bayescal_s": t_fit, "scipy_s": t_sp, "paired_ratio": paired,
                  "offset_diff": float(np.max(np.abs(np.asarray(cal.offset) - th[:3]))),
                  "profile": profile(lambda: _figures_in_line(lambda: bayescal.fit(r, sensor="accel")), FIT_PARTS)}
    m = simulate.simulate("mag", n=config.goal_mag_rows, noise=0.01, seed=11).readings
    bayescal.fit(m, sensor="mag", samples=config.goal_samples, progress=False)
    out["samples"]["profile"] = profile(
        lambda: bayescal.fit(m, sensor="mag", samples=config.goal_samples, progress=False), SAMPLE_PARTS)
    sessions, m = config.goal_fleet
    batch = [simulate.simulate("accel", n=m, noise=0.01, seed=1000 + i, noise_in="raw").readings
             for i in range(sessions)]
    bayescal.fit_many(batch[:2], sensor="accel")
    bayescal.fit_many(batch, sensor="accel")  # every batch shape compiled
    (t_many, _), (t_loop, _), paired = interleaved(lambda: bayescal.fit_many(batch, sensor="accel"),
                                                   lambda: [scipy_one_start(x) for x in batch],
                                                   max(1, min(config.speed_repeats, 3)))
    out["fleet"] = {"sessions": sessions, "rows": m, "bayescal_s": t_many, "scipy_loop_s": t_loop,
                    "paired_ratio": paired,
                    "profile": profile(lambda: _one_thread(lambda: bayescal.fit_many(batch, sensor="accel")),
                                       FLEET_PARTS)}
    out["load"] = [round(x, 2) for x in os.getloadavg()]
    out["cpu"] = f"{cpu_model()}, {os.cpu_count()} cores"  # the ratios differ between the shared machine's CPUs
    return out


def markdown(g: dict) -> str:
    s, c, f, fl = g["samples"], g["cli"], g["fit"], g["fleet"]
    rows = [
        [f"`bayescal fit F --samples {s['samples']}` ({s['rows']}-row magnetometer file)", f"{s['seconds']:.2f} s",
         f"{s['seconds'] / s['floor_s']:.2f}× `import jax, optimistix` ({s['floor_s']:.2f} s)", "≤ 5×"],
        [f"`bayescal.fit` on {f['rows']:.0e} accelerometer rows".replace("e+0", "e"), f"{f['bayescal_s']:.3f} s",
         f"{f['bayescal_s'] / f['scipy_s']:.2f}× one scipy `least_squares(method=\"lm\")` ({f['scipy_s']:.3f} s)",
         "≤ 1×"],
        [f"`bayescal.fit_many` of {fl['sessions']} sessions × {fl['rows']} rows", f"{fl['bayescal_s']:.2f} s",
         f"{fl['bayescal_s'] / fl['scipy_loop_s']:.2f}× a scipy loop ({fl['scipy_loop_s']:.2f} s)", "≤ 1×"],
        [f"`bayescal fit F` ({c['rows']}-row accelerometer file)", f"{c['seconds']:.2f} s",
         f"{c['seconds'] / c['floor_s']:.2f}× `import jax, optimistix` ({c['floor_s']:.2f} s)", "≤ 1.5×"],
    ]
    from .common import table

    def prof(p):
        return "; ".join(f"{k} {v:.2f} s" for k, v in p.items() if k != "total") + f" (total {p['total']:.2f} s)"

    return "\n".join([
        "Issue 16's four ratios (warm: caches filled, after a first call; medians of command runs, each timed in "
        "turns with the `import jax, optimistix` floor it is divided by; best of in-process repeats). scipy solves "
        "the radial residual from the data-mean start; bayescal does "
        "everything `fit` does (cleaning, three starts, the MAP of the geometric residual, Laplace, PSIS, the "
        "real-data checks, prior share, verdict, coverage).",
        "",
        table(["what", "time", "ratio", "goal"], rows),
        "",
        f"The {f['rows']}-row fit's offsets agree with scipy's to {f['offset_diff']:.2g} raw units (different residuals: "
        "geometric against radial)."
        + (f" In-process ratios above are best against best, each timed in turns with its scipy reference; the median "
           f"of the per-turn ratios: fit {f['paired_ratio']:.2f}×, fit_many {fl['paired_ratio']:.2f}×."
           if "paired_ratio" in f and "paired_ratio" in fl else ""),
        "",
        "Where the time goes (cProfile, one warm call in this process; parts overlap where one calls another):",
        "",
        f"- `bayescal.fit` on {f['rows']} rows, its figures in line (beside its last steps on a worker thread "
        "otherwise, whose time cProfile charges to the main thread's calls): "
        + (prof(f["profile"]) if "profile" in f else "not measured"),
        f"- `bayescal.fit(..., samples={s['samples']})` on the {s['rows']}-row magnetometer session, in process "
        "(no imports, no start-up): " + (prof(s["profile"]) if "profile" in s else "not measured"),
        f"- `bayescal.fit_many` of {fl['sessions']} sessions × {fl['rows']} rows, on one thread (its pipelines are "
        "threads, and cProfile sees one: this is the work they share): "
        + (prof(fl["profile"]) if "profile" in fl else "not measured"),
    ] + (["", f"Load average at the end of the run: {' / '.join(str(x) for x in g['load'])} (1 / 5 / 15 min; "
          "2 cores)." + (f" CPU: {g['cpu']}." if "cpu" in g else "")] if "load" in g else []))


GOALS_BEGIN = "Issue 16's four ratios"
GOALS_END = "Point fits (warm;"


def write(g: dict, results=None) -> Path:
    """Replace the four ratios and their profile in RESULTS.md's §4 (the text from :data:`GOALS_BEGIN` up to the
    point-fit table) with ``g``'s."""
    from .common import HERE

    path = Path(results or HERE / "RESULTS.md")
    text = path.read_text()
    lo, hi = text.index(GOALS_BEGIN), text.index(GOALS_END)
    path.write_text(text[:lo] + markdown(g) + "\n\n" + text[hi:])
    return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.speed_goals", description="Issue 16's four speed ratios, "
                                "each against its floor in one run, with the profiles behind them.")
    p.add_argument("--repeats", type=int, default=None, help="command runs per ratio (default: the full config's)")
    p.add_argument("--write", action="store_true", help="put the figures into benchmarks/RESULTS.md (§4)")
    p.add_argument("--json", default=None, metavar="PATH", help="also write the figures as JSON")
    args = p.parse_args(argv)
    config = Config.full(peers=False)
    if args.repeats:
        config.cli_repeats = config.speed_repeats = args.repeats
    g = run(config)
    print(markdown(g))
    if args.json:
        Path(args.json).write_text(json.dumps(g, indent=1))
    if args.write:
        print(write(g))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
