"""Speed, each figure a ratio measured in the same run on the same machine.

1. **Point fits** at n = 10³ … 10⁶ (accelerometer, full coverage, 1 % noise, triangular gauge,
   from the paper's OLS start, in bayescal's normalised coordinates): bayescal's jitted
   optimistix Levenberg–Marquardt (:func:`bayescal.fitting.nlls.solve_normalised`: closed-form
   Jacobian, damped normal equations by Cholesky) against ``scipy.optimize.least_squares``
   with an analytic Jacobian (``trf`` and ``lm``, tolerances 1e-10 to match bayescal's), and
   optimistix's defaults (QR, autodiff Jacobian; n ≤ 10⁵) for the record. Best of
   ``config.speed_repeats`` after one compiling call; the answers are compared.
2. **Batch** of sensors × points: one ``jax.vmap`` of ``solve_normalised`` against a Python loop
   of the same compiled solve and a loop of scipy (timed on ``batch_scipy_sensors``, scaled).
3. **End to end**: ``bayescal fit FILE`` on a 10 000-row file, second and later runs (JAX's
   persistent compilation cache warm), against ``python -c "import jax, optimistix"``.
4. **Import and first call** (trace + compile) costs, in fresh processes.
5. **Sampler** effective samples per second, when :mod:`bayescal.posterior.sample` exists.
"""

from __future__ import annotations

import compileall
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import ROOT, Config, best_time, fmt, table

GAUGE = "triangular"
SCIPY_TOL = 1e-10


# ----------------------------------------------------------------------------- the problem


def problem(n: int, seed: int = 1):
    """Normalised readings, the paper's start, and the normaliser, for one accelerometer session."""
    from bayescal import model
    from bayescal.fitting import nlls, ols
    from bayescal.sim import sensor as simulate

    s = simulate.simulate("accel", n=n, noise=0.01, seed=seed, noise_in="raw")
    norm = nlls.Normaliser.of(s.readings, 1.0)
    b, a = ols.paper_ols(s.readings)
    th0 = norm.to_normalised(model.theta_from(b, a, GAUGE), GAUGE)
    return norm.readings(s.readings), th0, norm


def residual_and_jacobian_np(theta, r):
    """Triangular-gauge radial residual and its analytic Jacobian in numpy (the scipy side)."""
    b, k, m = theta[:3], theta[3:6], theta[6:9]
    mm = np.array([[1.0, 0.0, 0.0], [m[0], 1.0, 0.0], [m[1], m[2], 1.0]])
    d = r - b
    w = d / k
    c = w @ mm.T
    rho = np.sqrt(np.einsum("ij,ij->i", c, c))
    u = c / rho[:, None]
    jac = np.empty((len(r), 9))
    jac[:, :3] = -u @ (mm / k[None, :])
    jac[:, 3:6] = -(u @ mm) * w / k
    jac[:, 6] = u[:, 1] * w[:, 0]
    jac[:, 7] = u[:, 2] * w[:, 0]
    jac[:, 8] = u[:, 2] * w[:, 1]
    return rho - 1.0, jac


def scipy_fit(th0, r, method: str = "trf", tol: float | None = SCIPY_TOL):
    """scipy's least squares of the radial residual with the analytic Jacobian; ``tol`` None: scipy's defaults."""
    from scipy.optimize import least_squares

    cache = {}

    def both(x):
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = residual_and_jacobian_np(x, r)
        return cache[key]

    tols = {} if tol is None else {"xtol": tol, "ftol": tol, "gtol": tol}
    sol = least_squares(lambda x: both(x)[0], th0, jac=lambda x: both(x)[1], method=method, **tols)
    return sol.x, sol.nfev


def _optimistix_defaults():
    """optimistix's LM as it comes (QR, autodiff Jacobian through A(θ)): the starting point of issue 2."""
    import jax
    import optimistix as optx

    from bayescal import model
    from bayescal.fitting import nlls

    def fn(theta, args):
        r, mask = args
        return model.residuals(theta, r, 1.0, GAUGE) * mask

    @jax.jit
    def solve(theta0, r, mask):
        sol = optx.least_squares(fn, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12), theta0, args=(r, mask),
                                 max_steps=nlls.MAX_STEPS, throw=False)
        return sol.value, sol.stats["num_steps"]

    return solve


def point_fits(config: Config) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from bayescal.fitting import nlls

    old = _optimistix_defaults()
    jax.clear_caches()  # so that "first call" is a compile even where another section used the same shape
    rows = []
    for n in config.speed_ns:
        r, th0, _ = problem(n)
        rj, t0, mask = jnp.asarray(r), jnp.asarray(th0), jnp.ones(n)
        t_compile = time.perf_counter()
        nlls.solve_normalised(t0, rj, mask, GAUGE)[0].block_until_ready()
        t_compile = time.perf_counter() - t_compile
        reps = config.speed_repeats if n <= 100_000 else max(1, min(config.speed_repeats, 3))
        if n == config.speed_ns[0]:
            for method in ("trf", "lm"):
                scipy_fit(th0, r, method)  # warm-up: first-call imports inside scipy
        # interleaved repeats: bayescal, scipy trf, scipy lm, so that a burst of load on the shared
        # machine hits both sides; best of each, and the median of the per-repeat ratios
        times, last = {"bayescal": [], "trf": [], "lm": []}, {}
        for _ in range(reps):
            t, out = best_time(lambda: nlls.solve_normalised(t0, rj, mask, GAUGE), 1)
            times["bayescal"].append(t)
            for method in ("trf", "lm"):
                t, last[method] = _wall(lambda: scipy_fit(th0, r, method), 1)
                times[method].append(t)
        th_bc = np.asarray(out[0])
        t_bc = min(times["bayescal"])
        row = {"n": n, "bayescal_s": t_bc, "compile_s": t_compile, "steps": int(out[2]), "converged": bool(out[1]),
               "repeats": reps}
        for method, (xm, nf) in last.items():
            row[f"scipy_{method}_s"] = min(times[method])
            row[f"scipy_{method}_nfev"] = int(nf)
            row[f"scipy_{method}_maxrel"] = float(np.max(np.abs(xm - th_bc) / np.maximum(np.abs(th_bc), 1.0)))
        row["scipy_best_s"] = min(row["scipy_trf_s"], row["scipy_lm_s"])
        row["speedup"] = row["scipy_best_s"] / t_bc
        row["speedup_median_pairs"] = float(np.median([min(a, b) / c for a, b, c in
                                                       zip(times["trf"], times["lm"], times["bayescal"])]))
        if n <= 100_000:
            old(t0, rj, mask)[0].block_until_ready()
            t_old, out_old = best_time(lambda: old(t0, rj, mask), reps)
            row["optimistix_default_s"] = t_old
            row["optimistix_default_maxrel"] = float(np.max(np.abs(np.asarray(out_old[0]) - th_bc) /
                                                            np.maximum(np.abs(th_bc), 1.0)))
        rows.append(row)
    return rows


def _wall(fn, repeats):
    best, out = float("inf"), None
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


# ----------------------------------------------------------------------------- batch


def batch(config: Config) -> dict:
    import jax
    import jax.numpy as jnp

    from bayescal.fitting import nlls

    sensors, m = config.batch
    probs = [problem(m, seed=100 + i) for i in range(sensors)]
    r = jnp.asarray(np.stack([p[0] for p in probs]))
    th0 = jnp.asarray(np.stack([p[1] for p in probs]))
    mask = jnp.ones((sensors, m))
    solve = jax.jit(jax.vmap(lambda t, x, w: nlls.solve_normalised(t, x, w, GAUGE)))
    solve(th0, r, mask)[0].block_until_ready()
    t_batch, out = best_time(lambda: solve(th0, r, mask), max(1, min(config.speed_repeats, 3)))
    th_batch = np.asarray(out[0])
    one = lambda i: nlls.solve_normalised(th0[i], r[i], mask[i], GAUGE)  # noqa: E731
    one(0)[0].block_until_ready()
    t = time.perf_counter()
    loop = [np.asarray(one(i)[0]) for i in range(sensors)]
    t_loop = time.perf_counter() - t
    k = min(config.batch_scipy_sensors, sensors)
    t = time.perf_counter()
    sp = [scipy_fit(probs[i][1], probs[i][0], "lm")[0] for i in range(k)]
    t_scipy = (time.perf_counter() - t) * sensors / k
    return {
        "sensors": sensors, "points": m, "batch_s": t_batch, "loop_s": t_loop, "scipy_loop_s": t_scipy,
        "scipy_sensors_timed": k, "converged": int(np.sum(np.asarray(out[1]))),
        "max_rel_batch_vs_loop": float(np.max(np.abs(th_batch - np.stack(loop)) / np.maximum(np.abs(th_batch), 1.0))),
        "max_rel_batch_vs_scipy": float(np.max(np.abs(th_batch[:k] - np.stack(sp)) / np.maximum(np.abs(th_batch[:k]), 1.0))),
    }


# ----------------------------------------------------------------------------- processes


def _cli() -> list[str]:
    """The ``bayescal`` command, its bytecode compiled first: ``pip install .`` writes it, and an editable
    install on its first import, except where PYTHONDONTWRITEBYTECODE is set (as on the shared machine), and
    then every command compiles bayescal's source again (0.25 s of a 10 000-row fit's 2.1 s, measured)."""
    compileall.compile_dir(str(ROOT / "bayescal"), quiet=1)
    exe = Path(sys.executable).parent / "bayescal"
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "import sys; from bayescal.cli.main import main; sys.exit(main())"]


def _time_cmd(cmd, env=None, repeats=3) -> tuple[float, list[float], int]:
    times, rc = [], 0
    for _ in range(max(repeats, 1)):
        t = time.perf_counter()
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(ROOT), timeout=600)
        times.append(time.perf_counter() - t)
        rc = rc or out.returncode
        if out.returncode != 0:  # a command that failed was not what we meant to time
            raise RuntimeError(f"{' '.join(map(str, cmd))[:120]} exited {out.returncode}: {out.stderr.strip()[-300:]}")
    return statistics.median(times), times, rc


def end_to_end(config: Config) -> dict:
    from bayescal.sim import sensor as simulate

    with tempfile.TemporaryDirectory(prefix="bayescal-bench-") as tmp:
        tmp = Path(tmp)
        path = simulate.simulate("accel", n=config.cli_rows, noise=0.01, seed=5).to_csv(tmp / "session.csv")
        env = {**os.environ, "BAYESCAL_CACHE_DIR": str(tmp / "cache")}
        cmd = _cli() + ["fit", str(path), "--out", str(tmp / "cal.json")]
        first, _, rc1 = _time_cmd(cmd, env, 1)
        warm, times, rc = _time_cmd(cmd, env, config.cli_repeats)
        base, base_times, _ = _time_cmd([sys.executable, "-c", "import jax, optimistix"], env, config.cli_repeats)
    return {"rows": config.cli_rows, "first_s": first, "warm_s": warm, "warm_runs": times, "rc": rc or rc1,
            "import_jax_optimistix_s": base, "ratio": warm / base}


_FIRST_CALL = r"""
import time, sys
t0 = time.perf_counter()
import jax, jax.numpy as jnp
from bayescal.fitting import nlls
t1 = time.perf_counter()
sys.path.insert(0, {root!r})
from benchmarks.speed import problem
r, th0, _ = problem({n})
r, th0, m = jnp.asarray(r), jnp.asarray(th0), jnp.ones({n})
t2 = time.perf_counter(); nlls.solve_normalised(th0, r, m, "triangular")[0].block_until_ready(); t3 = time.perf_counter()
nlls.solve_normalised(th0, r, m, "triangular")[0].block_until_ready(); t4 = time.perf_counter()
print(t1 - t0, t3 - t2, t4 - t3)
"""


def startup(config: Config) -> dict:
    env = dict(os.environ)
    reps = max(1, min(config.cli_repeats, 3))
    out = {}
    for label, cmd in (("python -c pass", [sys.executable, "-c", "pass"]),
                       ("import bayescal", [sys.executable, "-c", "import bayescal"]),
                       ("import jax, optimistix", [sys.executable, "-c", "import jax, optimistix"]),
                       ("import bayescal.fitting.nlls (jax, optimistix, lineax)", [sys.executable, "-c", "import bayescal.fitting.nlls"]),
                       ("bayescal --help", _cli() + ["--help"])):
        out[label] = _time_cmd(cmd, env, reps)[0]
    n = 10_000 if max(config.speed_ns) >= 10_000 else max(config.speed_ns)
    code = _FIRST_CALL.format(root=str(ROOT), n=n)
    first = {}
    with tempfile.TemporaryDirectory(prefix="bayescal-cache-") as tmp:
        for label, extra in (("cold (no persistent cache)", []), ("persistent cache, 1st process", [tmp]),
                             ("persistent cache, 2nd process", [tmp])):
            pre = ""
            if extra:
                pre = (f"import jax; jax.config.update('jax_compilation_cache_dir', {extra[0]!r}); "
                       "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0); "
                       "jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)\n")
            res = subprocess.run([sys.executable, "-c", pre + code], capture_output=True, text=True, env=env,
                                 cwd=str(ROOT), timeout=600)
            try:
                imp, first_call, second = (float(x) for x in res.stdout.split())
            except ValueError:
                imp = first_call = second = float("nan")
            first[label] = {"import_s": imp, "first_call_s": first_call, "second_call_s": second}
    return {"imports": out, "first_call": first, "first_call_n": n}


# ----------------------------------------------------------------------------- sampler


def sampler(config: Config) -> dict | None:
    from . import estimators

    if not estimators.posterior_available():
        return None
    import bayescal
    from bayescal.sim import sensor as simulate

    s = simulate.simulate("accel", n=2000, noise=0.01, seed=9)
    try:
        estimators.fit_posterior(bayescal, s.readings, "accel", 1.0, 50)  # compile for this shape
        t = time.perf_counter()
        cal = estimators.fit_posterior(bayescal, s.readings, "accel", 1.0, config.posterior_samples)
        seconds = time.perf_counter() - t
    except Exception as e:  # the sampler failing is a result of the benchmark, reported as such
        return {"error": f"{type(e).__name__}: {e}"[:200]}
    ess = _find(cal.posterior, "ess")
    return {"samples": config.posterior_samples, "seconds": seconds, "min_ess": min(ess) if ess else None,
            "ess_per_s": (min(ess) / seconds) if ess else None}


def _find(obj, prefix: str) -> list[float]:
    """Every number under a key starting with ``prefix`` in a nested dict/list."""
    found = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if str(k).startswith(prefix):
                found += [float(x) for x in np.ravel(np.asarray(v, dtype=float)) if np.isfinite(x)] if _numeric(v) else []
            found += _find(v, prefix) if isinstance(v, (dict, list)) else []
    elif isinstance(obj, list):
        for v in obj:
            found += _find(v, prefix)
    return found


def _numeric(v) -> bool:
    try:
        np.asarray(v, dtype=float)
        return True
    except (TypeError, ValueError):
        return False


# ----------------------------------------------------------------------------- section


def run(config: Config, progress=None) -> dict:
    out = {}
    from . import speed_goals

    for name, fn in (("goals", speed_goals.run), ("points", point_fits), ("batch", batch), ("end_to_end", end_to_end),
                     ("startup", startup), ("sampler", sampler)):
        out[name] = fn(config)
        if progress:
            progress(name)
    return out


def markdown(result: dict) -> str:
    rows = []
    for r in result["points"]:
        rows.append([f"{r['n']:.0e}".replace("e+0", "e"), f"{1e3 * r['bayescal_s']:.1f}", r["steps"],
                     f"{1e3 * r['scipy_trf_s']:.1f}", f"{1e3 * r['scipy_lm_s']:.1f}",
                     f"**{r['speedup']:.2f}×**", f"{r.get('speedup_median_pairs', float('nan')):.2f}×",
                     fmt(max(r["scipy_trf_maxrel"], r["scipy_lm_maxrel"]), 2),
                     f"{1e3 * r['optimistix_default_s']:.1f}" if "optimistix_default_s" in r else "–",
                     f"{1e3 * r['compile_s']:.0f}"])
    from . import speed_goals

    b, e, st = result["batch"], result["end_to_end"], result["startup"]
    parts = ([speed_goals.markdown(result["goals"]), ""] if "goals" in result else []) + [
        "Point fits (warm; times in ms, best of 3–5 interleaved repeats). *speed-up* = best "
        "scipy (faster of trf and lm) / bayescal, best against best; *median of paired ratios* compares the runs "
        "made back to back, which is steadier when the shared machine's load changes during the run. "
        "Goal (issue 2): > 1 at every n ≥ 1e4 and ≥ 2 at 1e6. bayescal's time includes 3 Gauss–Newton polishing "
        "steps after LM converges (`nlls._polish`).",
        "",
        table(["n", "bayescal LM", "LM steps", "scipy trf", "scipy lm", "speed-up (best vs best)",
               "median of paired ratios", "max rel. diff vs scipy",
               "optimistix defaults (QR, autodiff)", "first call (compile) ms"], rows),
        "",
        f"**Batch** {b['sensors']} sensors × {b['points']} points: one vmapped solve {b['batch_s']:.3f} s "
        f"({1e3 * b['batch_s'] / b['sensors']:.2f} ms a sensor, {b['converged']}/{b['sensors']} converged); "
        f"a Python loop of the same compiled solve {b['loop_s']:.2f} s (×{b['loop_s'] / b['batch_s']:.1f}); "
        f"a scipy loop {b['scipy_loop_s']:.2f} s (timed on {b['scipy_sensors_timed']} sensors, scaled; "
        f"×{b['scipy_loop_s'] / b['batch_s']:.1f}). Batched vs looped answers agree to "
        f"{fmt(b['max_rel_batch_vs_loop'], 2)} (relative), vs scipy to {fmt(b['max_rel_batch_vs_scipy'], 2)}.",
        "",
        f"**End to end** `bayescal fit` on a {e['rows']}-row file: first run {e['first_s']:.2f} s (compiles, fills the "
        f"persistent cache), later runs {e['warm_s']:.2f} s (median) against `python -c \"import jax, optimistix\"` "
        f"{e['import_jax_optimistix_s']:.2f} s: **ratio {e['ratio']:.2f}** (goal ≤ 2).",
        "",
        table(["start-up (fresh process, median)", "s"], [[k, f"{v:.3f}"] for k, v in st["imports"].items()]),
        "",
        table([f"first call of solve_normalised, n = {st['first_call_n']}", "import s", "first call s", "second call s"],
              [[k, f"{v['import_s']:.2f}", f"{v['first_call_s']:.2f}", f"{v['second_call_s']:.3f}"]
               for k, v in st["first_call"].items()]),
    ]
    sp = result.get("sampler")
    if sp and "error" in sp:
        parts += ["", f"**Sampler**: failed ({sp['error']})."]
    elif sp:
        parts += ["", f"**Sampler**: {sp['samples']} samples in {sp['seconds']:.2f} s; min ESS "
                      f"{fmt(sp['min_ess'])}, **{fmt(sp['ess_per_s'])} effective samples / s**."]
    else:
        parts += ["", "**Sampler**: not measured (no `bayescal.posterior.sample` yet)."]
    return "\n".join(parts)


def figure(result: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = result["points"]
    n = [r["n"] for r in pts]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(n, [r["bayescal_s"] for r in pts], "o-", label="bayescal LM (optimistix, closed-form J, Cholesky)")
    ax.plot(n, [r["scipy_trf_s"] for r in pts], "s--", label="scipy least_squares trf (analytic J)")
    ax.plot(n, [r["scipy_lm_s"] for r in pts], "^--", label="scipy least_squares lm (analytic J)")
    old = [(r["n"], r["optimistix_default_s"]) for r in pts if "optimistix_default_s" in r]
    if old:
        ax.plot(*zip(*old), "x:", label="optimistix LM defaults (QR, autodiff)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("readings n")
    ax.set_ylabel("seconds per fit (warm)")
    ax.legend(fontsize=7)
    ax.set_title("Point fit time")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
