"""Posterior speed: effective samples per second, emcee beside the Laplace approximation (issue 3).

``python -m benchmarks.bench_posterior [--write]`` on one simulated accelerometer session, n = 2000,
10 parameters (triangular gauge: offset, scale, 3 misalignment angles, and σ). ESS/s is the smallest
``ess_bulk`` over all free parameters divided by the wall time (warm: everything compiled first).
numpyro's NUTS runs only if numpyro is already installed. ``--write`` puts the table between the
``<!-- posterior -->`` markers of benchmarks/RESULTS.md (another script owns the rest of that file).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
MARK_BEGIN, MARK_END = "<!-- posterior -->", "<!-- /posterior -->"
FREE = [("offset", (i,)) for i in range(3)] + [("scale", (i,)) for i in range(3)] + \
       [("misalignment", (1, 0)), ("misalignment", (2, 0)), ("misalignment", (2, 1)), ("sigma", ())]


def min_ess(post) -> float:
    return float(min(np.asarray(post[k]["ess_bulk"])[idx] for k, idx in FREE))


def sds(post) -> np.ndarray:
    return np.array([np.asarray(post[k]["sd"])[idx] for k, idx in FREE])


def emcee_run(prob, phi, steps, moves, seed=0):
    """Time ``run_emcee`` alone and summarise with ArviZ; returns (seconds, min ess, post, tau)."""
    from bayescal.posterior import sampler, summary

    saved = sampler.MOVES
    sampler.MOVES = moves
    try:
        t = time.perf_counter()
        run = prob.run_emcee(phi, steps, None, seed, False)
        seconds = time.perf_counter() - t
    finally:
        sampler.MOVES = saved
    idata = summary.to_datatree(prob, run)
    post = summary.summarise(idata, prob, run, {"weight": 1.0})
    return seconds, min_ess(post), post, float(np.max(run.tau))


def laplace_run(prob, cal, draws=20000, seed=0):
    """Mode + Laplace covariance + independent draws: seconds and the draws' sd per parameter."""
    from bayescal.posterior import summary

    t = time.perf_counter()
    phi = prob.find_mode(prob.starts(cal.theta))
    cov = prob.laplace(phi)
    z = np.random.default_rng(seed).multivariate_normal(phi, cov, draws)
    d = summary.derived_batch(prob.theta_of(z), prob.gauge)
    d["sigma"] = prob.sigma_of(z)
    seconds = time.perf_counter() - t
    sd = np.array([np.std(d[k], axis=0)[idx] for k, idx in FREE])
    return seconds, sd


def cli_wall(n, samples) -> float:
    from bayescal.sim.sensor import simulate

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "accel.csv"
        simulate("accel", n=n, noise=0.01, seed=7).to_csv(path)
        cmd = [sys.executable, "-m", "bayescal.cli.main", "fit", str(path), "--samples", str(samples), "--quiet"]
        subprocess.run(cmd, check=True, capture_output=True)  # fills the compilation cache
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True)
        return time.perf_counter() - t


def run(n=2000, steps=3000, cli_samples=5000, cli=True) -> dict:
    import bayescal
    from bayescal.posterior import priors, problem, sampler
    from bayescal.sim.sensor import simulate

    s = simulate("accel", n=n, noise=0.01, seed=0)
    cal = bayescal.fit(s.readings, sensor="accel")
    pr = priors.resolve(priors.prior_for("accel"), s.readings, 1.0)
    prob = problem.Problem.build(s.readings, 1.0, cal.model, pr, "gaussian")
    phi = prob.find_mode(prob.starts(cal.theta))
    out = {"n": n, "steps": steps, "load": os.getloadavg(), "rows": []}
    reference = None
    for label, moves in (("emcee, independence (Laplace t) 0.7 + DE 0.3 [default]", sampler.MOVES),
                         ("emcee, DE 0.8 + DE snooker 0.2", (("de", 0.8), ("de-snooker", 0.2))),
                         ("emcee, stretch (emcee's default move)", (("stretch", 1.0),))):
        emcee_run(prob, phi, 100, moves)  # warm-up: compile
        seconds, ess, post, tau = emcee_run(prob, phi, steps, moves)
        if reference is None:
            reference = sds(post)
        out["rows"].append({"method": label, "seconds": seconds, "min_ess": ess, "ess_per_s": ess / seconds,
                            "tau": tau, "sd_vs_default": float(np.max(np.abs(sds(post) / reference - 1)))})
    laplace_run(prob, cal)  # warm-up
    seconds, sd = laplace_run(prob, cal)
    out["rows"].append({"method": "Laplace approximation (mode + Hessian, 20000 independent draws)",
                        "seconds": seconds, "min_ess": 20000.0, "ess_per_s": 20000.0 / seconds, "tau": 1.0,
                        "sd_vs_default": float(np.max(np.abs(sd / reference - 1)))})
    out["numpyro"] = "installed" if importlib.util.find_spec("numpyro") else "not installed (not run)"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        full = bayescal.fit(s.readings, sensor="accel", samples=steps, progress=False)
        out["sample_call"] = {"seconds": time.perf_counter() - t, "min_ess": min_ess(full.posterior)}
    if cli:
        out["cli"] = {"samples": cli_samples, "seconds": cli_wall(n, cli_samples)}
    return out


def table(res) -> str:
    la = res["load"]
    lines = [
        "## Posterior (issue 3): effective samples per second",
        "",
        f"One simulated accelerometer session, n = {res['n']}, 10 parameters (offset, scale, 3 misalignment "
        f"angles, σ); {res['steps']} steps of 24 walkers after compilation; ESS = the smallest ess_bulk over "
        f"the 10 parameters. Measured with `python -m benchmarks.bench_posterior --write` on the shared 2-core "
        f"machine (load average {la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f} while it ran: other jobs shared the cores).",
        "",
        "| method | wall s | min ess_bulk | ESS/s | autocorrelation time (steps) | max sd difference vs default |",
        "|---|---|---|---|---|---|",
    ]
    for r in res["rows"]:
        lines.append(f"| {r['method']} | {r['seconds']:.2f} | {r['min_ess']:.0f} | **{r['ess_per_s']:,.0f}** | "
                     f"{r['tau']:.1f} | {100 * r['sd_vs_default']:.1f} % |")
    lines.append(f"| numpyro NUTS | – | – | – | – | {res['numpyro']} |")
    sc = res["sample_call"]
    lines += ["", f"- The whole `bayescal.fit(..., samples={res['steps']})` call (least squares, mode, model checks, "
                  f"emcee, ArviZ summary, the diagonal model and PSIS-LOO): {sc['seconds']:.1f} s, min ess_bulk "
                  f"{sc['min_ess']:.0f} ({sc['min_ess'] / sc['seconds']:,.0f} per second)."]
    if "cli" in res:
        lines.append(f"- `bayescal fit FILE --samples {res['cli']['samples']}` (n = {res['n']}, warm compilation "
                     f"cache, imports included): {res['cli']['seconds']:.1f} s wall. Goal: 10 s.")
    lines.append("- Goal (issue 3): at least 500 effective samples per second on 2 CPU cores.")
    return "\n".join(lines) + "\n"


def write_results(text: str, path: Path = RESULTS) -> bool:
    """Replace the text between the posterior markers of RESULTS.md; False if the file does not exist."""
    from benchmarks.common import write_block

    return write_block(path, MARK_BEGIN, MARK_END, text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=2000)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--cli-samples", type=int, default=5000)
    p.add_argument("--no-cli", action="store_true", help="skip timing the command line")
    p.add_argument("--write", action="store_true", help="write the table into benchmarks/RESULTS.md (if it exists)")
    args = p.parse_args(argv)
    from bayescal.runtime import enable_compilation_cache

    enable_compilation_cache()
    res = run(args.n, args.steps, args.cli_samples, not args.no_cli)
    text = table(res)
    print(text)
    if args.write and not write_results(text):
        print("benchmarks/RESULTS.md does not exist: figures printed only", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
