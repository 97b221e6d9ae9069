"""Fleet calibration speed (issue 9): sensors per second, batched against one-at-a-time, in one run.

    .venv/bin/python -m benchmarks.bench_fleet                 # 1000 sensors × 500 points
    .venv/bin/python -m benchmarks.bench_fleet --write         # also into benchmarks/RESULTS.md

The problem: accelerometers, full coverage, 1 % noise, 500 points each, triangular gauge.
Every figure is measured after a warm-up run of the same shapes (compilation excluded),
once, in this process (the two ``fit_many`` rows: medians of :data:`PIPELINE_TURNS` turns, taken in
turn); CPU seconds are given beside wall seconds because the machine may be shared. The rows:

- ``fit_many`` — :func:`bayescal.fleet.tray.fit_many`: the whole of ``bayescal.fit`` for every
  sensor (cleaning, three starts, batched LM, Laplace, quality, Calibration objects), in one pipeline a
  thread; beside it the same as one pipeline whose batches run on threads (as it was before);
- its parts: the per-sensor preparation (cleaning, normalising, the three closed-form
  starts), the batched multi-start LM (:mod:`bayescal.fleet.batch_lm`, re-batched after
  ``fleet.ROUNDS`` steps, stragglers by optimistix), and the rest (Laplace, delta method, quality);
- ``batched LM, one start`` — the same least squares from the paper's start only, polished:
  the figure comparable to a scipy loop;
- ``optimistix vmapped, one start`` — what fit_many ran before batch_lm: optimistix's LM
  under ``jax.vmap`` in batches of 32 (one while loop per batch);
- ``loop of bayescal.fit`` — timed on ``--loop-sensors`` sensors and scaled;
- ``loop of scipy`` — ``scipy.optimize.least_squares`` (``lm``, analytic Jacobian,
  tolerances 1e-10) from the paper's start, one start per sensor.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

MARK_BEGIN, MARK_END = "<!-- fleet -->", "<!-- /fleet -->"
RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
PIPELINE_TURNS = 4  # fit_many and fit_many as one pipeline, timed in turns (medians)


def _clock(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - w, time.process_time() - c, out


def _prepared(data):
    """The tray's preparation of array sessions, as :func:`bayescal.fit_many` runs it: cleaned, normalised, with
    their closed-form starts."""
    from bayescal.fleet import tray

    read = [(tray.FleetRow(str(i)), tray.read_session(d, None)) for i, d in enumerate(data)]
    prepared = tray._prepare(read, None, 1.0)
    tray._add_starts(prepared)
    return prepared


def sessions(n_sensors: int, n_points: int):
    from bayescal.sim import sensor as simulate

    return [simulate.simulate("accel", n=n_points, noise=0.01, seed=i).readings for i in range(n_sensors)]


def bench(n_sensors: int, n_points: int, loop_sensors: int, scipy_sensors: int, batch_size: int,
          straggler_sensors: int = 192) -> dict:
    import jax

    from bayescal import fit
    from bayescal.fitting import nlls
    from bayescal.fleet import tray as fleet

    from .speed import scipy_fit

    data = sessions(n_sensors, n_points)
    out = {"sensors": n_sensors, "points": n_points, "batch_size": batch_size,
           "cpus": os.cpu_count(), "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
           "jax": jax.__version__, "device": str(jax.devices()[0]), "first_pass_steps": fleet.FIRST_PASS_STEPS}

    # fit_many, whole pipeline (warm-up run of the same shapes first), in turns with fit_many as one pipeline
    # whose batches run on threads (what it was before the pipelines): medians of PIPELINE_TURNS turns each
    def one_pipeline():
        cut = fleet.pipeline_chunks
        fleet.pipeline_chunks = lambda n, size, threads: [(0, n)]  # one chunk: one pipeline, batches on threads
        try:
            return fleet.fit_many(data, batch_size=batch_size)
        finally:
            fleet.pipeline_chunks = cut

    tables = [fleet.table(fleet.fit_many(data, batch_size=batch_size)), fleet.table(one_pipeline())]
    turns = {"fit_many": [], "fit_many_one_pipeline": []}
    for _ in range(PIPELINE_TURNS):
        turns["fit_many"].append(_clock(lambda: fleet.fit_many(data, batch_size=batch_size))[:2])
        turns["fit_many_one_pipeline"].append(_clock(one_pipeline)[:2])
    for key, runs in turns.items():
        out[key] = tuple(float(np.median([r[k] for r in runs])) for k in (0, 1))
    out["pipeline_turns"] = PIPELINE_TURNS
    out["pipelines"] = min(fleet.THREADS, len(fleet.pipeline_chunks(len(data), batch_size, fleet.THREADS)))
    out["pipelines_same_rows"] = all(a == b for a, b in zip(*tables) if a["converged"] or a["error"])

    # its parts, with the same functions fit_many runs
    w, c, prepared = _clock(lambda: _prepared(data))
    out["prepare"] = (w, c)
    w, c, _ = _clock(lambda: fleet._solve_starts(prepared, batch_size))
    out["multistart_lm"] = (w, c)
    steps = [s.steps for p in prepared for s in p.tried]
    out["solves"] = len(steps)
    out["steps_mean"] = float(np.mean(steps))
    out["stragglers"] = int(sum(1 for s in steps if s > fleet.FIRST_PASS_STEPS))
    out["rest"] = _clock(lambda: fleet._finish(prepared, batch_size))[:2]

    # one start per sensor: the least squares alone, batch_lm as fit_many runs it
    jobs = [(p, "paper", p.norm.to_normalised(next(iter(p.starts))[1], p.gauge)) for p in prepared]
    fleet._solve(jobs, batch_size)
    w, c, res = _clock(lambda: fleet._solve(jobs, batch_size))
    out["batched_one_start"] = (w, c)
    out["one_start_converged"] = int(sum(r[1] for r in res))
    theta_batched = np.stack([r[0] for r in res])

    # the same with optimistix under vmap (what fit_many ran before batch_lm)
    th0 = np.stack([t for _, _, t in jobs])
    r = np.stack([p.padded for p in prepared])
    mask = np.stack([p.mask for p in prepared])
    solve = fleet._solver_fn("triangular", nlls.MAX_STEPS)

    def one_start():
        res = []
        for lo in range(0, n_sensors, 32):
            res.append(solve(th0[lo:lo + 32], r[lo:lo + 32], mask[lo:lo + 32]))
        return jax.block_until_ready(res)

    one_start()
    w, c, res = _clock(one_start)
    out["vmap_one_start"] = (w, c)
    theta_vmap = np.concatenate([np.asarray(x[0]) for x in res])
    out["batched_vs_optimistix_maxrel"] = float(np.max(np.abs(theta_batched - theta_vmap)
                                                       / np.maximum(np.abs(theta_vmap), 1.0)))

    # a loop of bayescal.fit (same compiled shape after the first)
    fit(data[0])
    w, c, _ = _clock(lambda: [fit(d) for d in data[:loop_sensors]])
    out["fit_loop"] = (w * n_sensors / loop_sensors, c * n_sensors / loop_sensors)
    out["fit_loop_timed_on"] = loop_sensors

    # a loop of scipy from the same start, in the same normalised coordinates
    scipy_fit(th0[0], r[0][: n_points])
    w, c, xs = _clock(lambda: [scipy_fit(th0[i], prepared[i].padded[: n_points], "lm")[0]
                               for i in range(scipy_sensors)])
    out["scipy_loop"] = (w * n_sensors / scipy_sensors, c * n_sensors / scipy_sensors)
    out["scipy_timed_on"] = scipy_sensors
    xs = np.array(xs)
    out["scipy_vs_batched_maxrel"] = float(np.max(np.abs(xs - theta_batched[:scipy_sensors])
                                                  / np.maximum(np.abs(theta_batched[:scipy_sensors]), 1.0)))
    out.update(stragglers(batch_size, n_sensors=straggler_sensors, n_runoff=max(1, straggler_sensors // 24)))
    out["load"] = [round(x, 2) for x in os.getloadavg()]
    return out


def stragglers(batch_size: int, n_sensors: int = 192, n_runoff: int = 8, n_points: int = 500) -> dict:
    """The multi-start LM on a tray where a few sessions cover only a cap (they run off: 256 steps),
    with the running solves re-batched after ``fleet.ROUNDS`` steps and without (each batch runs as
    long as its slowest solve, up to the budget)."""
    from bayescal.fleet import tray as fleet
    from bayescal.sim import sensor as simulate

    data = [simulate.simulate("accel", n=n_points, noise=0.01, seed=10_000 + i,
                              coverage="cap" if i % (n_sensors // n_runoff) == 0 else "full").readings
            for i in range(n_sensors)]

    def run(rounds):
        old = fleet.ROUNDS
        fleet.ROUNDS = rounds
        try:
            prepared = _prepared(data)
            return _clock(lambda: fleet._solve_starts(prepared, batch_size))[:2]
        finally:
            fleet.ROUNDS = old

    out = {"straggler_tray": (n_sensors, n_runoff), "rounds": list(fleet.ROUNDS)}
    for name, rounds in (("rebatched", fleet.ROUNDS), ("one_pass", ())):
        run(rounds)  # compile
        out[f"straggler_{name}"] = run(rounds)
    return out


def markdown(res: dict) -> str:
    n = res["sensors"]

    def line(name, key, note=""):
        w, c = res[key]
        return f"| {name} | {w:.3f} | {c:.3f} | {n / w:,.0f} | {note} |"

    ratio = res["scipy_loop"][0] / res["batched_one_start"][0]
    rows = [
        f"Fleet calibration, {n} accelerometers × {res['points']} points (full coverage, 1 % noise), "
        f"after compilation, one run; {res['cpus']} CPUs ({res['machine']}), JAX {res['jax']} on {res['device']}, "
        f"batches of {res['batch_size']} solves. `python -m benchmarks.bench_fleet`."
        + (f" Load average at the end: {' / '.join(str(x) for x in res['load'])} (shared machine)." if "load" in res
           else ""),
        "",
        "| what | wall s | CPU s | sensors/s (wall) | note |",
        "|---|---:|---:|---:|---|",
        line("`fit_many` (all of `fit`, batched)", "fit_many",
             "3 starts screened (the others solved only where the least-cost one does not converge), Laplace, "
             f"quality, Calibration objects; {res['pipelines']} pipelines, one a thread; median of "
             f"{res['pipeline_turns']} turns"),
        line("`fit_many` as one pipeline, its batches on threads (before round 14)", "fit_many_one_pipeline",
             "in turns with the row above; converged rows "
             + ("the same" if res["pipelines_same_rows"] else "NOT the same")),
        line("— preparation (clean, normalise, 3 starts)", "prepare",
             "numpy, batched per length, in chunks on threads (3 least squares, an eigendecomposition)"),
        line("— multi-start LM (batch_lm)", "multistart_lm",
             f"the starts' costs, then {res['solves']} solves, mean {res['steps_mean']:.1f} steps, {res['stragglers']} past the "
             f"budget of {res['first_pass_steps']} (solved again by optimistix)"),
        line("— the rest (choice, polish, Laplace, delta method, quality)", "rest",
             "batched Jacobians, covariances and session coverage; per-sensor Calibration objects"),
        line("batched LM (batch_lm), one start per sensor", "batched_one_start",
             f"{res['one_start_converged']} of {n} converged; polished"),
        line("optimistix LM under `jax.vmap`, one start", "vmap_one_start",
             f"batches of 32; max rel. diff. from batch_lm {res['batched_vs_optimistix_maxrel']:.1e}"),
        line("loop of `bayescal.fit`", "fit_loop", f"timed on {res['fit_loop_timed_on']}, scaled"),
        line("loop of scipy `least_squares` (lm)", "scipy_loop",
             f"timed on {res['scipy_timed_on']}, scaled; one start; max rel. diff. from batch_lm "
             f"{res['scipy_vs_batched_maxrel']:.1e}"),
        "",
        f"Least squares alone, one start: batched **{ratio:.2f}×** the speed of the scipy loop "
        f"({res['batched_one_start'][0]:.3f} s against {res['scipy_loop'][0]:.3f} s; goal: 1000 sensors in ≤ 0.3 s). "
        f"All of `fit` for every sensor: `fit_many` **{res['fit_loop'][0] / res['fit_many'][0]:.1f}×** the loop of "
        f"`fit` ({res['fit_many'][0]:.2f} s against {res['fit_loop'][0]:.1f} s).",
    ]
    ns, nr = res["straggler_tray"]
    rows += [
        "",
        f"A slow sensor and the batch: multi-start LM on {ns} sessions of which {nr} cover only a 60° cap "
        "(they run off, 256 steps from every start):",
        "",
        "| LM passes | wall s | CPU s | sensors/s (wall) |",
        "|---|---:|---:|---:|",
    ]
    for key, text in (("straggler_rebatched", f"solves still running re-batched after {res['rounds']} steps, "
                                              f"budget {res['first_pass_steps']}, then optimistix (fit_many)"),
                      ("straggler_one_pass", "no re-batching: each batch runs as long as its slowest solve")):
        w, c = res[key]
        rows.append(f"| {text} | {w:.3f} | {c:.3f} | {ns / w:,.0f} |")
    return "\n".join(rows) + "\n"


def write_results(text: str, path: Path = RESULTS) -> bool:
    """Replace the text between the fleet markers of RESULTS.md; False if the file does not exist."""
    from benchmarks.common import write_block

    return write_block(path, MARK_BEGIN, MARK_END, text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sensors", type=int, default=1000)
    p.add_argument("--points", type=int, default=500)
    p.add_argument("--loop-sensors", type=int, default=100, help="sensors the loop of fit is timed on")
    p.add_argument("--scipy-sensors", type=int, default=1000, help="sensors the scipy loop is timed on")
    p.add_argument("--straggler-sensors", type=int, default=192, help="sessions of the straggler tray (1 in 24 a cap)")
    p.add_argument("--batch-size", type=int, default=None, help="solves per vmapped call (default fleet.BATCH_SIZE)")
    p.add_argument("--write", action="store_true", help="write the table into benchmarks/RESULTS.md (if it exists)")
    args = p.parse_args(argv)
    from bayescal.fleet import tray as fleet

    res = bench(args.sensors, args.points, min(args.loop_sensors, args.sensors),
                min(args.scipy_sensors, args.sensors), args.batch_size or fleet.BATCH_SIZE, args.straggler_sensors)
    text = markdown(res)
    print(text)
    if args.write and not write_results(text):
        print(f"{RESULTS} does not exist: not written")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
