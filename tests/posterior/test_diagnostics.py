"""The numpy summary of a chain (bayescal.posterior.diagnostics) against ArviZ's, the draws' DataTree built only when
read (bayescal.draws), and emcee imported without scipy.stats (bayescal.posterior.sampler.import_emcee)."""

import statistics
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest

import bayescal
from bayescal import draws as _draws
from bayescal.posterior import diagnostics as d
from bayescal.sim.sensor import simulate


def test_ndtri_is_the_normal_quantile():
    nd = statistics.NormalDist()
    p = np.concatenate([np.linspace(1e-9, 1 - 1e-9, 4001), np.logspace(-300, -1, 60), [0.075, 0.425, 0.5, 0.925]])
    ref = np.array([nd.inv_cdf(v) for v in p])
    assert np.max(np.abs(d.ndtri(p) - ref)) < 1e-14


def _chains(seed=0, chains=24, draws=500):
    """AR(1) chains (ρ 0.8), one rounded (ties), one with chain offsets (r_hat > 1), one constant."""
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(4, chains, draws))
    x = np.zeros_like(e)
    for t in range(1, draws):
        x[..., t] = 0.8 * x[..., t - 1] + e[..., t]
    x[1] = np.round(x[1], 1)
    x[2] += np.arange(chains)[:, None] * 0.1
    x[3] = 2.5
    return x


@pytest.mark.parametrize("steps,walkers", [(1, 4), (7, 24), (100, 24), (257, 1), (300, 24)])
def test_autocorr_time_is_emcees(steps, walkers):
    """The one-FFT autocorrelation time equals emcee's integrated_time (tol 0) to rounding, NaN for a constant
    coordinate included; a chain of another correlation gives another τ (the comparison can fail)."""
    from emcee.autocorr import integrated_time

    x = np.moveaxis(_chains(seed=steps, chains=walkers, draws=steps), (0, 1, 2), (2, 1, 0))  # (steps, walkers, 4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = integrated_time(x, tol=0, quiet=True)
        got = d.autocorr_time(x)
    assert np.isnan(got[3]) and np.isnan(ref[3])
    np.testing.assert_allclose(got[:3], ref[:3], rtol=1e-12, atol=0)
    if steps >= 100:
        white = np.random.default_rng(0).normal(size=x.shape)
        assert np.all(d.autocorr_time(white)[:3] < 0.5 * got[:3])


@pytest.mark.parametrize("seed", [0, 1])
def test_ess_rhat_hdi_equal_arviz(seed):
    from arviz_stats.base import array_stats

    x = _chains(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = {"bulk": array_stats.ess(x, method="bulk"), "mean": array_stats.ess(x, method="mean"),
               "rhat": array_stats.rhat(x), "hdi": array_stats.hdi(x, 0.94, axis=(-2, -1))}
    np.testing.assert_allclose(d.ess_bulk(x), ref["bulk"], rtol=1e-10)
    np.testing.assert_allclose(d.ess_mean(x), ref["mean"], rtol=1e-10)
    np.testing.assert_allclose(d.rhat(x), ref["rhat"], rtol=1e-12, equal_nan=True)
    assert d.rhat(x)[2] > 1.01  # offset chains: the check can fail
    lo, hi = d.hdi(x, 0.94)
    np.testing.assert_array_equal(lo, ref["hdi"][..., 0])
    np.testing.assert_array_equal(hi, ref["hdi"][..., 1])


def test_the_draws_and_the_file_summary():
    """The fit keeps the draws as arrays; reading ``cal.draws`` builds the DataTree once; every statistic of the
    calibration file's posterior equals arviz_stats.summary on that tree."""
    import xarray as xr
    from arviz_stats import summary

    r = simulate("accel", n=2000, noise=0.01, seed=41).readings  # test_posterior's session: its compiled shapes
    cal = bayescal.fit(r, samples=300, seed=2)
    held = _draws.stored(cal)
    assert isinstance(held, _draws.Draws) and held.posterior["offset"].shape[-1] == 3  # not built by the fit
    tree = cal.draws
    assert isinstance(tree, xr.DataTree) and cal.draws is tree  # built on reading, once
    np.testing.assert_array_equal(tree["posterior"]["offset"].values, held.posterior["offset"])
    assert list(tree["posterior"]["misalignment"].dims) == ["chain", "draw", "axis", "column"]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        s = summary(tree, ci_kind="hdi", ci_prob=0.94, fmt="xarray", round_to="none", kind="all")
    labels = {"mean": "mean", "sd": "sd", "hdi_low": "hdi94_lb", "hdi_high": "hdi94_ub", "ess_bulk": "ess_bulk",
              "r_hat": "r_hat"}
    for name in ("offset", "scale", "misalignment", "matrix", "sigma"):
        varies = np.asarray(cal.posterior[name]["sd"]) > 0
        for key, label in labels.items():
            ref = np.asarray(s[name].sel(summary=label).values, dtype=float)
            mine = np.asarray(cal.posterior[name][key], dtype=float)
            np.testing.assert_allclose(np.where(varies, mine, 0), np.where(varies, ref, 0), rtol=1e-9, atol=1e-12,
                                       err_msg=f"{name} {key}")
    cal.draws = None
    assert cal.draws is None and _draws.stored(cal) is None


def test_a_calibration_pickled_before_the_draws_were_lazy_keeps_its_tree():
    """An object pickled when ``draws`` was a plain field has it in its ``__dict__``; it still reads."""
    import pickle

    cal = bayescal.fit(simulate("accel", n=300, noise=0.01, seed=1).readings)
    state = dict(cal.__dict__)
    state.pop("_draws_held", None)
    state["draws"] = "a tree"
    old = type(cal).__new__(type(cal))
    old.__dict__.update(state)
    back = pickle.loads(pickle.dumps(old))
    assert _draws.stored(back) == "a tree" and back.draws == "a tree"


def test_a_sampled_fit_imports_neither_arviz_nor_scipy_stats(tmp_path):
    """``fit --samples`` writes its file without ArviZ, xarray, pandas or scipy.stats (a second of start-up);
    emcee's KDE move, which wants scipy.stats, still works afterwards."""
    path = tmp_path / "accel.csv"
    simulate("accel", n=2000, noise=0.01, seed=41).to_csv(path)  # the shapes of test_posterior's CLI sessions
    code = textwrap.dedent(f"""
        import sys
        from bayescal.cli.main import main
        assert main(["fit", {str(path)!r}, "--samples", "120", "--out", {str(tmp_path / 'cal.json')!r}]) == 0
        heavy = [m for m in ("arviz_base", "arviz_stats", "xarray", "pandas", "scipy.stats") if m in sys.modules]
        assert not heavy, heavy
        import emcee
        import numpy as np
        s = emcee.EnsembleSampler(8, 2, lambda x: -0.5 * float(x @ x), moves=emcee.moves.KDEMove())
        s.run_mcmc(np.random.default_rng(0).normal(size=(8, 2)), 5)
        assert "scipy.stats" in sys.modules
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)  # the user's cache
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]
