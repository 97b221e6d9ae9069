"""``python -m benchmarks.run [--quick] [--only SECTION ...] [--no-peers] [--out DIR]``.

Runs every benchmark and rewrites ``RESULTS.md``, ``results.json`` and the PNG figures in
``benchmarks/`` (or ``--out``). ``--quick`` is the reduced grid (under 5 minutes on 2 cores);
the default is the full grid (50 seeds a cell: about an hour on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .common import Config, environment, fmt, table

SECTIONS = ("accuracy", "crlb", "coverage", "speed", "realdata")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n\n")[1])
    p.add_argument("--quick", action="store_true", help="reduced grid (under 5 minutes)")
    p.add_argument("--only", nargs="+", choices=SECTIONS, help="run only these sections")
    p.add_argument("--no-peers", action="store_true", help="skip circuitpython-mag-cal and ctef (no peers venv)")
    p.add_argument("--out", default=None, help="write RESULTS.md, results.json and figures here (default benchmarks/)")
    p.add_argument("--merge", action="store_true",
                   help="keep the sections not run from the existing results.json (e.g. rerun --only speed when the "
                        "machine is quiet) and rewrite the report from both")
    args = p.parse_args(argv)
    kw = {"peers": not args.no_peers}
    if args.out:
        kw["out_dir"] = Path(args.out)
    config = Config.quick(**kw) if args.quick else Config.full(**kw)
    run(config, sections=args.only or SECTIONS, log=lambda msg: print(msg, file=sys.stderr, flush=True),
        merge=args.merge)
    print(Path(config.out_dir) / "RESULTS.md")
    return 0


def run(config: Config, sections=SECTIONS, log=None, merge: bool = False) -> dict:
    """Run ``sections`` under ``config``; write the report; return the results.

    With ``merge``, sections not run now are taken from the ``results.json`` already in ``out_dir``
    (their environment and timing lines are kept as they were measured)."""
    from . import accuracy, coverage_intervals, crlb, realdata, speed

    log = log or (lambda msg: None)
    out_dir = Path(config.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = environment()
    results, seconds = {"config": config.name, "environment": env}, {}

    def timed(name, fn):
        log(f"[bench] {name} …")
        t = time.perf_counter()
        results[name] = fn()
        seconds[name] = time.perf_counter() - t
        log(f"[bench] {name} done in {seconds[name]:.1f} s")

    if "accuracy" in sections or "coverage" in sections:
        timed("accuracy", lambda: accuracy.run(config, progress=lambda k: log(f"  cell {k}")))
    if "crlb" in sections:
        timed("crlb", lambda: crlb.run(config))
    if "coverage" in sections:
        timed("coverage", lambda: coverage_intervals.run(results["accuracy"]))
    if "speed" in sections:
        timed("speed", lambda: speed.run(config, progress=lambda k: log(f"  speed {k}")))
    if "realdata" in sections and config.realdata:
        timed("realdata", lambda: realdata.run(config, progress=lambda k: log(f"  {k}")))
    results["seconds"] = seconds
    results["provenance"] = {k: {"date": env["date"], "load": env["load"], "config": config.name}
                             for k in results if k in SECTIONS}
    if merge and (out_dir / "results.json").exists():
        results = _merged(json.loads((out_dir / "results.json").read_text()), results, sections)
    figures = write_figures(results, out_dir) if config.figures else []
    text = report(results, config, figures, kept_block(out_dir / "RESULTS.md"), kept_block(out_dir / "RESULTS.md", "fleet"),
                  kept_block(out_dir / "RESULTS.md", "guidance"), kept_block(out_dir / "RESULTS.md", "pool"),
                  kept_block(out_dir / "RESULTS.md", "issue16"))
    (out_dir / "RESULTS.md").write_text(text)
    (out_dir / "results.json").write_text(json.dumps(_jsonable(_without_runs(results)), indent=1) + "\n")
    return results


def write_figures(results: dict, out_dir: Path) -> list[str]:
    from . import accuracy, speed

    made = []
    for name, key, fn in (("accuracy_efficiency.png", "accuracy", accuracy.figure),
                          ("speed.png", "speed", speed.figure),
                          ("realdata.png", "realdata", realdata_figure)):
        if key in results and (key != "realdata" or results[key].get("present")):
            fn(results[key], out_dir / name)
            made.append(name)
    return made


def realdata_figure(result: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from . import estimators

    rows = [r for r in result["rows"] if "residual" in r]
    names = result["estimators"]
    fig, ax = plt.subplots(figsize=(10, 0.5 * len(rows) + 1.5))
    h = 0.8 / (len(names) + 2)
    for j, name in enumerate(["raw", *names, "reference"]):
        vals = []
        for r in rows:
            v = r["raw"] if name == "raw" else r.get("reference") if name == "reference" else r["residual"].get(name)
            vals.append(v if isinstance(v, float) else np.nan)
        label = {"raw": "raw sphere fit", "reference": "published reference"}.get(name) or estimators.LABEL[name]
        ax.barh(np.arange(len(rows)) + j * h, vals, height=h, label=label)
    ax.set_yticks(np.arange(len(rows)) + 0.4, [f"{r['file'].split('/')[-1][:38]} ({r['sensor']})" for r in rows],
                  fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("residual % after calibration, 100·std(|c| − F)/F")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


POSTERIOR_BEGIN, POSTERIOR_END = "<!-- posterior -->", "<!-- /posterior -->"
FLEET_BEGIN, FLEET_END = "<!-- fleet -->", "<!-- /fleet -->"
GUIDANCE_BEGIN, GUIDANCE_END = "<!-- guidance -->", "<!-- /guidance -->"
POOL_BEGIN, POOL_END = "<!-- pool -->", "<!-- /pool -->"
BLOCKS = {"posterior": (POSTERIOR_BEGIN, POSTERIOR_END, "bench_posterior"), "fleet": (FLEET_BEGIN, FLEET_END, "bench_fleet"),
          "guidance": (GUIDANCE_BEGIN, GUIDANCE_END, "bench_guidance"), "pool": (POOL_BEGIN, POOL_END, "bench_pool"),
          "issue16": ("<!-- issue16 -->", "<!-- /issue16 -->", None)}  # a hand-measured note: kept, never made


def kept_block(path: Path, name: str = "posterior") -> str:
    """The section that ``python -m benchmarks.bench_<name> --write`` owns (between its markers), kept as it is."""
    begin, end, script = BLOCKS[name]
    if path.exists():
        old = path.read_text()
        if begin in old and end in old:
            inner = old.split(begin, 1)[1].split(end, 1)[0]
            return f"{begin}{inner}{end}"
    if script is None:
        return ""
    return f"{begin}\n_Not run yet: `python -m benchmarks.{script} --write` fills this part._\n{end}"


def report(results: dict, config: Config, figures: list[str], posterior_block: str = "", fleet_block: str = "",
           guidance_block: str = "", pool_block: str = "", issue16_block: str = "") -> str:
    from . import accuracy, coverage_intervals, crlb, realdata, speed

    env = results["environment"]
    secs = results.get("seconds", {})
    lines = [
        "# bayescal benchmarks",
        "",
        f"Generated by `python -m benchmarks.run{' --quick' if config.name == 'quick' else ''}` "
        f"(`make bench{'-quick' if config.name == 'quick' else ''}`), grid **{config.name}**. Do not edit by hand.",
        "",
        table(["", ""], [
            ["date", env["date"]], ["machine", env["machine"]], ["CPUs", env["cpus"]],
            ["load average at start (1, 5, 15 min)", ", ".join(str(x) for x in env["load"])],
            ["OS / Python", f"{env['os']} / {env['python']}"], ["git", env["git"]],
            ["packages", ", ".join(f"{k} {v}" for k, v in env["versions"].items())],
            ["wall time per section", ", ".join(f"{k} {v:.0f} s" for k, v in secs.items())],
            ["GPU", "none (this task was not lent a GPU machine; all figures are CPU)"],
        ]),
        "",
        "> The machine is shared (2 cores, several engineers running tests at the same time): wall-clock "
        "figures are noisy. Each speed ratio compares two things timed in the same run, best of repeats, "
        "which cancels much of that; absolute times are upper bounds.",
    ]
    prov = results.get("provenance", {})
    if len({v["date"] for v in prov.values()}) > 1:
        lines += ["", "> Sections come from different runs (`--merge`): " + "; ".join(
            f"{k} {v['date']} ({v.get('config') or '?'} grid, load {', '.join(str(x) for x in v['load'])})"
            for k, v in prov.items()) + "."]
    lines += ["", "## Headlines", "", *headlines(results)]
    if "accuracy" in results:
        lines += ["", "## 1. Accuracy against the truth and the Cramér–Rao bound", "", accuracy.markdown(results["accuracy"])]
        if "accuracy_efficiency.png" in figures:
            lines += ["", "![efficiency](accuracy_efficiency.png)"]
    if "crlb" in results:
        lines += ["", "## 2. The Cramér–Rao bound", "", crlb.markdown(results["crlb"])]
    if "coverage" in results:
        lines += ["", "## 3. Credible / confidence interval coverage", "", coverage_intervals.markdown(results["coverage"])]
    if "speed" in results:
        lines += ["", "## 4. Speed", "", speed.markdown(results["speed"])]
        if "speed.png" in figures:
            lines += ["", "![speed](speed.png)"]
    if posterior_block:
        lines += ["", "### Posterior sampler in detail (`benchmarks/bench_posterior.py --write`)", "", posterior_block]
    if fleet_block:
        lines += ["", "### Fleet calibration (`python -m benchmarks.bench_fleet --write`)", "", fleet_block]
    if issue16_block:  # a measured before/after note, kept as written
        lines += ["", "### Issue 16: the tray's per-session work, before and after", "", issue16_block]
    if guidance_block:
        lines += ["", "### The live view's suggestion (`python -m benchmarks.bench_guidance --write`)", "", guidance_block]
    if pool_block:
        lines += ["", "### Pooling a lot (`python -m benchmarks.bench_pool --write`)", "", pool_block]
    if "realdata" in results:
        lines += ["", "## 5. Real recordings", "", realdata.markdown(results["realdata"])]
        if "realdata.png" in figures:
            lines += ["", "![real data](realdata.png)"]
    lines += ["", "## Notes", "", NOTES]
    return "\n".join(lines) + "\n"


NOTES = """\
- **Gauge.** The norm fixes only b and AᵀA. Estimators return A in different gauges (paper: diagonal;
  bayescal: triangular for the accelerometer, symmetric for the magnetometer; ctef: diag(a)·R·Vᵀ with an
  arbitrary rotation), so every comparison with the truth is made on the *triangular gauge of (b, AᵀA)*,
  which is gauge-invariant, made dimensionless as φ = (b/k̄, k/k̄, m) (k̄ = mean true scale): offsets in
  field units, scales relative, couplings in radians. The CRLB is computed for the same φ, so
  trace(CRLB)/MSE is comparable across estimators. Heading errors use the symmetric gauge sqrtm(AᵀA) for
  every estimator (a compass with soft iron and no rotation), so an estimator's arbitrary rotation does not
  count against it.
- **Noise model.** Simulated noise is isotropic Gaussian on the raw readings (`noise_in="raw"`, sd =
  noise·F·k̄ counts), as the CRLB assumes. Least squares on the radial residual |A(r − b)| − F is then not
  exactly maximum likelihood (it is for noise isotropic in the calibrated frame) and its radial residual is
  biased by about σ²/F at high noise: both cost efficiency at 3 % noise and large n.
- **Partial coverage.** On band and cap cells the bound itself is large (nearly unidentifiable
  directions); an estimator that stays near its start is biased and can show an MSE *below* the bound
  (efficiency > 1). That is not a violation: the CRLB holds for unbiased estimators only. Read those cells
  with the failure and flag rates.
- **Sampling error of the efficiency.** With 50 seeds a cell, trace(CRLB)/MSE has a sampling error of
  roughly ±10–15 % (the squared errors are correlated across parameters); the 1.1–1.25 seen for least
  squares at n = 200 is within about 2σ of 1. The one-session check in §2 (200 noise draws) gives 1.02.
  Slow estimators (posterior, ctef: 3 seeds a cell) have efficiencies good to a factor of about 1.5 only.
- **Speed noise.** On this shared machine scipy's MINPACK `lm` at n = 10⁶ took between 1.2 s and 7 s in
  repeats minutes apart, bayescal between 1.0 s and 1.7 s; the ratios in §4 move by a factor of two from run
  to run. bayescal's solve is 5–7 LM steps plus 3 Gauss–Newton polishing steps (`nlls._polish`, which makes
  batched and single fits agree to 1e-13), each a pass over the n×9 Jacobian; scipy's is 4–5 Jacobians.
- **Speed changes made for this benchmark** (`bayescal/nlls.py`): the residual has a closed-form
  Jacobian (`jax.custom_jvp`, one pass over the readings instead of 9 forward-mode passes through A(θ)); the
  damped normal equations are solved by Cholesky (`lineax.Normal(Cholesky)`) instead of optimistix's default
  QR of the (n+9)×9 system; and the LM absolute tolerance is 1e-10 instead of 1e-12 (in normalised
  coordinates offsets and couplings sit near 0, where 1e-12 asked for more than rounding gives: 5–10
  rejected steps after convergence). Answers agree with the previous solver to 1e-8 relative with identical
  converged flags on 642 fits over every coverage, gauge and noise level; the column *optimistix defaults*
  shows the previous solver's cost.
"""


def headlines(results: dict) -> list[str]:
    from . import accuracy

    out = []
    if "speed" in results:
        sp = results["speed"]
        ratios = ", ".join(f"n = {r['n']:.0e}: {r['speedup']:.2f}×".replace("e+0", "e") for r in sp["points"])
        out.append(f"- **Least squares vs scipy** (`least_squares`, analytic Jacobian, faster of trf/lm): {ratios}.")
        b = sp["batch"]
        out.append(f"- **Batch** {b['sensors']} × {b['points']}: {b['batch_s']:.2f} s vmapped, "
                   f"×{b['scipy_loop_s'] / b['batch_s']:.1f} faster than a scipy loop.")
        e = sp["end_to_end"]
        out.append(f"- **`bayescal fit`** on {e['rows']} rows (warm cache): {e['warm_s']:.2f} s = "
                   f"{e['ratio']:.2f}× `import jax, optimistix` ({e['import_jax_optimistix_s']:.2f} s).")
    if "accuracy" in results:
        h = accuracy.headline(results["accuracy"])
        from .estimators import LABEL

        eff = "; ".join(f"{LABEL[k]} {fmt(v[1], 2)} (range {fmt(v[0], 2)}–{fmt(v[2], 2)})"
                        for k, v in h["efficiency_full_1pct"].items())
        out.append(f"- **Efficiency** trace(CRLB)/MSE on full coverage at 1 % noise (median over n and distortion): {eff}.")
        eff = "; ".join(f"{LABEL[k]} {fmt(v[1], 2)} (range {fmt(v[0], 2)}–{fmt(v[2], 2)})"
                        for k, v in h["efficiency_cap_1pct"].items())
        out.append(f"- **Efficiency on cap** (72° cap), same measure, runs that did not fail: {eff}.")
        fails = "; ".join(f"{LABEL[k]} " + " / ".join(f"{cov} {fmt(100 * v, 2)} %" for cov, v in d.items())
                          for k, d in h["failure_by_coverage"].items())
        out.append(f"- **Failure rate** by coverage: {fails}.")
    if "coverage" in results:
        from .coverage_intervals import GROUPS, pooled_coverage

        cov = results["coverage"]
        parts = []
        for kind in ("full", "band", "cap"):
            p = pooled_coverage(cov["laplace"], cov["cells"], kind)
            if p:
                parts.append(f"{kind} " + " / ".join(f"{fmt(100 * p[g][0], 3)}" for g in GROUPS if g in p)
                             + f" % (prior-held {fmt(100 * max(p[g][3] for g in GROUPS if g in p), 2)} %)")
        if parts:
            out.append("- **Interval coverage**, nominal 90 %, bayescal fit, offset / scale / misalignment: "
                       + "; ".join(parts) + ".")
    if "crlb" in results:
        c = results["crlb"]["check"]
        out.append(f"- **CRLB check**: least squares over {c['seeds']} noise draws (n = {c['n']}, full, 1 %): "
                   f"trace(empirical cov)/trace(CRLB) = {fmt(c['trace_emp'] / c['trace_crlb'])}.")
    return out


def _merged(old: dict, new: dict, sections) -> dict:
    """``old`` (from results.json) with the sections in ``new`` replaced; notes which run gave which."""
    old = _restore(old)
    out = dict(old)
    for key in ("accuracy", "crlb", "coverage", "speed", "realdata"):
        if key in new:
            out[key] = new[key]
    if "coverage" in out and "accuracy" in out:
        out["coverage"] = dict(out["coverage"], cells=out["accuracy"]["cells"])
    out["seconds"] = {**old.get("seconds", {}), **new.get("seconds", {})}
    out["environment"] = new["environment"]
    earlier = {k: {"date": old["environment"]["date"], "load": old["environment"]["load"], "config": old.get("config")}
               for k in old if k in SECTIONS}
    out["provenance"] = {**earlier, **old.get("provenance", {}), **new["provenance"]}
    out.pop("merged_from", None)
    return out


def _restore(x):
    """Undo :func:`_jsonable`'s strings for non-finite floats."""
    if isinstance(x, dict):
        return {k: _restore(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_restore(v) for v in x]
    if x in ("inf", "-inf", "nan"):
        return float(x)
    return x


def _without_runs(results: dict) -> dict:
    out = dict(results)
    if "accuracy" in out:
        out["accuracy"] = {k: v for k, v in out["accuracy"].items() if k != "runs"}
    if "coverage" in out:
        out["coverage"] = {k: v for k, v in out["coverage"].items() if k != "cells"}
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else str(float(x))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


if __name__ == "__main__":
    sys.exit(main())
