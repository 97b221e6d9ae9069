"""The posterior (emcee + ArviZ), priors, significance, honesty on real data, and ``fit --samples``.

Statistical tests use fixed seeds and state their tolerances. The slowest runs (more sessions, longer
chains, the full recordings) are marked ``slow``; a smaller version of each stays in the default run.
"""

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest

import bayescal
from bayescal import model as _model
from bayescal.cli.main import main
from bayescal.errors import InputError
from bayescal.posterior import checks, priors
from bayescal.posterior.sample import sample
from bayescal.readings.formats import read_readings
from bayescal.sim.sensor import directions, distort, simulate

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "realdata"
KEYS = ("offset", "scale", "misalignment", "matrix")
STATS = ("mean", "sd", "hdi_low", "hdi_high", "ess_bulk", "r_hat")
FREE = {"triangular": [(1, 0), (2, 0), (2, 1)], "symmetric": [(1, 0), (2, 0), (2, 1)]}


def _fit(readings, sensor="accel", **kw):
    kw.setdefault("progress", False)
    return bayescal.fit(readings, sensor=sensor, **kw)


# ---------------------------------------------------------------------------
# priors and building blocks
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("gauge", ["triangular", "symmetric", "diagonal"])
def test_prior_jacobian_closed_form_matches_autodiff(gauge):
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(1)
    a = np.diag([1 / 310.0, 1 / 290.0, 1 / 305.0]) + 2e-5 * rng.normal(size=(3, 3))
    theta = jnp.asarray(_model.theta_from(rng.normal(size=3) * 50, a, gauge))
    jac = jax.jacfwd(lambda t: priors.coordinates(t, gauge))(theta)
    assert float(priors.log_jacobian(theta, gauge)) == pytest.approx(float(jnp.linalg.slogdet(jac)[1]), rel=1e-12)


def test_prior_centres_never_come_from_a_fit_or_the_data_mean():
    """Offsets are centred on 0; without nominal_scale the gain is centred on median |r| / F; with it, on it."""
    s = simulate("mag", n=500, coverage="cap", seed=3)
    p = priors.resolve(priors.prior_for("mag"), s.readings, 1.0)
    assert np.allclose(np.exp(p.log_k_mean), np.median(np.linalg.norm(s.readings, axis=1)))
    assert p.gain_source == "median |r| / F"
    assert p.scale_sd == 0.25 and p.coupling_sd == 0.15 and p.offset_sd == 5.0
    nominal = priors.resolve(priors.prior_for("accel", {"nominal_scale": 16384}), s.readings, 1.0)
    assert np.allclose(np.exp(nominal.log_k_mean), 16384) and nominal.gain_source == "nominal_scale"
    assert np.allclose(nominal.log_k_cov(), 0.05 ** 2 * np.eye(3))  # no gain term when the sensitivity is given
    # the prior density at b = 0 is highest whatever the data mean
    import jax.numpy as jnp

    par = {k: jnp.asarray(v) for k, v in priors.params(nominal, "triangular").items()}
    base = np.array([0, 0, 0, 16384, 16384, 16384, 0, 0, 0.0])
    shifted = base + np.array([2000.0, 0, 0, 0, 0, 0, 0, 0, 0])
    assert float(priors.log_density(jnp.asarray(base), "triangular", par)) > float(
        priors.log_density(jnp.asarray(shifted), "triangular", par))


def test_prior_files_toml_and_json(tmp_path):
    toml = tmp_path / "p.toml"
    toml.write_text("scale_sd = 0.1\nnominal_scale = [16384, 16300, 16500]\n")
    p = priors.prior_for("accel", toml)
    assert p.scale_sd == 0.1 and p.nominal_scale == (16384.0, 16300.0, 16500.0)
    js = tmp_path / "p.json"
    js.write_text(json.dumps({"prior": {"coupling_sd": 0.2, "nu": 3}}))
    p = priors.prior_for("mag", js)
    assert p.coupling_sd == 0.2 and p.nu == 3.0 and p.scale_sd == 0.25
    assert priors.prior_for("accel", {"offset_sd": 2}).offset_sd == 2.0
    with pytest.raises(InputError, match="unknown prior setting 'scale'"):
        priors.prior_for("accel", {"scale": 1})
    with pytest.raises(InputError, match="must be a positive number"):
        priors.prior_for("accel", {"scale_sd": -1})
    bad = tmp_path / "bad.toml"
    bad.write_text("scale_sd = = 1\n")
    with pytest.raises(InputError, match="not valid TOML"):
        priors.prior_for("accel", bad)


def test_degree3_harmonics_orthonormal_and_orthogonal_to_the_ellipsoid():
    """Mean square 1 and mutually orthogonal over the sphere; orthogonal to every function of degree ≤ 2."""
    k = np.arange(40000) + 0.5  # Fibonacci lattice: near-exact quadrature on the sphere
    z = 1 - 2 * k / len(k)
    phi = math.pi * (1 + 5 ** 0.5) * k
    u = np.column_stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z])
    y3 = checks.harmonics3(u)
    np.testing.assert_allclose(y3.T @ y3 / len(u), np.eye(7), atol=2e-3)
    low = np.column_stack([np.ones(len(u)), u, u[:, [0]] * u, u[:, [1]] * u[:, 1:], u[:, [2]] ** 2])
    assert np.max(np.abs(low.T @ y3 / len(u))) < 2e-3


@pytest.mark.parametrize("sensor, gauge", [("accel", "triangular"), ("mag", "symmetric"), ("accel", "diagonal")])
def test_the_checks_directions_from_the_normalised_readings_are_the_calibrated_readings(sensor, gauge):
    """``distances_and_directions`` (one pass, normalised coordinates): the distances of ``distances`` to the bit, and
    the directions of the calibrated readings ``A (r − b)`` in sensor units to rounding; ``harmonics3_rows`` is
    ``harmonics3`` to the bit."""
    from bayescal.fitting.nlls import Normaliser
    from bayescal.posterior.likelihood import distances, distances_and_directions

    s = simulate(sensor, n=3000, noise=0.01, seed=12)
    norm = Normaliser.of(s.readings, s.field)
    theta = _model.theta_from(np.asarray(s.truth["offset"]), np.asarray(s.truth["matrix"]), gauge)
    th_n = norm.to_normalised(theta, gauge)
    rn = norm.readings(s.readings)
    d, u = distances_and_directions(th_n, rn, gauge)
    np.testing.assert_array_equal(d, distances(th_n, rn, gauge, np))
    c = _model.apply(s.readings, theta[:3], _model.matrix(theta, gauge, np))
    np.testing.assert_allclose(np.column_stack(u), c / np.linalg.norm(c, axis=1)[:, None], rtol=0, atol=1e-13)
    np.testing.assert_array_equal(checks.harmonics3_rows(*u).T, checks.harmonics3(np.column_stack(u)))
    off = np.zeros_like(theta)
    off[:3] = 0.1 * np.ptp(s.readings, axis=0)
    wrong = norm.to_normalised(theta + off, gauge)  # the check can fail: another offset, other directions
    assert np.max(np.abs(np.column_stack(distances_and_directions(wrong, rn, gauge)[1]) - np.column_stack(u))) > 1e-3


def test_model_checks_stay_quiet_on_iid_data_and_fire_on_correlated_data():
    s = simulate("accel", n=2000, seed=11)
    e = np.random.default_rng(0).normal(size=2000)
    assert checks.ljung_box(e, 10)[1] > 0.01
    smooth = np.convolve(e, np.ones(25) / 5, mode="same")  # correlated over ~25 rows
    assert checks.ljung_box(smooth, 10)[1] < 1e-10
    basis = checks.harmonics3(s.directions)
    s2, lr = checks.discrepancy_ml(0.01 * e, basis)
    assert lr < checks.LR_CRIT
    s2, lr = checks.discrepancy_ml(0.01 * e + 0.004 * basis[:, 2], basis)  # a degree-3 misfit
    assert lr > checks.LR_CRIT and 1e-3 < math.sqrt(s2) < 1e-2


# ---------------------------------------------------------------------------
# well-determined data: posterior vs least squares, output layout
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def full_accel():
    s = simulate("accel", n=2000, noise=0.01, seed=21)
    return s, _fit(s.readings, samples=800)


def test_posterior_agrees_with_least_squares_and_laplace(full_accel):
    s, cal = full_accel
    post = cal.posterior
    assert post["converged"] and post["likelihood"]["weight"] == 1.0 and post["likelihood"]["discrepancy_sd"] == 0
    for key, idx, label in _model.derived_labels(cal.model):
        mean, sd = post[key]["mean"][idx], post[key]["sd"][idx]
        ls, laplace = np.asarray(getattr(cal, key))[idx], cal.uncertainty[key][idx]
        assert abs(mean - ls) < sd, label  # posterior mean within one posterior sd of least squares
        assert abs(sd / laplace - 1) < 0.2, label  # Laplace sd and posterior sd within 20 %
        assert post[key]["r_hat"][idx] < 1.01 and post[key]["ess_bulk"][idx] > 400, label
    assert post["from_prior"] == []


def test_posterior_output_layout(full_accel, tmp_path):
    import xarray as xr

    s, cal = full_accel
    post = cal.posterior
    for key in KEYS:
        for stat in STATS:
            assert np.shape(post[key][stat]) == np.shape(getattr(cal, key)), (key, stat)
    assert set(STATS) <= set(post["sigma"]) and np.ndim(post["sigma"]["mean"]) == 0
    assert {"walkers", "steps", "autocorr_time", "burn_in", "thin", "draws", "likelihood", "prior"} <= set(post)
    assert post["walkers"] == 24 and post["steps"] <= post["max_steps"] == 800 and post["ess_target"] == 400
    # fixed entries: the unit diagonal of M and the zeros above it
    assert post["misalignment"]["sd"][0, 0] == 0 and np.isnan(post["misalignment"]["r_hat"][0, 1])
    idata = cal.draws
    assert isinstance(idata, xr.DataTree)
    tree = idata["posterior"]
    assert {"offset", "scale", "misalignment", "matrix", "sigma"} <= set(tree.data_vars)
    assert list(tree["offset"].dims) == ["chain", "draw", "axis"] and list(tree["axis"].values) == ["x", "y", "z"]
    sig = cal.significance
    assert set(sig["terms"]) == {"x-offset", "y-offset", "z-offset", "misalignment yx", "misalignment zx",
                                 "misalignment zy"}
    # the calibration file gains posterior and significance, in strict JSON, and reads back
    path = cal.save(tmp_path / "cal.json")
    data = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert "_idata" not in data and "_report_lines" not in data
    assert np.shape(data["posterior"]["misalignment"]["hdi_low"]) == (3, 3)
    back = bayescal.Calibration.load(path)
    assert back.significance["terms"]["x-offset"]["hdi_excludes_0"] in (True, False)
    text = cal.summary()
    assert "94% HDI" in text and "ess_bulk" in text and "r_hat" in text and "significance:" in text


def test_sampling_again_replaces_the_report_lines(full_accel):
    s, cal = full_accel
    sample(cal, s.readings, samples=200, compare=False, progress=False)
    lines = cal.summary().splitlines()
    assert sum("posterior: emcee" in line for line in lines) == 1
    lines = lines[[i for i, line in enumerate(lines) if "posterior: emcee" in line][0]:]  # the posterior's part
    assert sum("noise sigma" in line for line in lines) == 1 and "24 walkers x 200 steps" in "".join(lines)


def test_short_chain_warns_and_says_how_many_steps_suffice():
    s = simulate("accel", n=1000, noise=0.01, coverage="cap", seed=5)
    cal = _fit(s.readings, samples=60, compare=False)
    post = cal.posterior
    assert not post["converged"] and post["steps_needed"] > 60
    assert post["steps_needed"] >= math.ceil(50 * post["autocorr_time"])
    text = cal.summary()
    assert "shorter than 50 autocorrelation times" in text and f"--samples {post['steps_needed']}" in text
    assert np.all(np.isfinite(post["offset"]["mean"]))


# ---------------------------------------------------------------------------
# coverage by simulation
# ---------------------------------------------------------------------------

def _coverage(sensor, sessions, n, steps, first_seed):
    hits = {"offset": [], "scale": [], "misalignment": []}
    for seed in range(first_seed, first_seed + sessions):
        s = simulate(sensor, n=n, noise=0.01, seed=seed)
        cal = _fit(s.readings, sensor=sensor, samples=steps, compare=False)
        draws = cal.draws["posterior"]
        for key in hits:
            d = np.asarray(draws[key].values).reshape((-1,) + np.shape(s.truth[key]))
            lo, hi = np.quantile(d, [0.05, 0.95], axis=0)  # central 90 % credible interval
            t = np.asarray(s.truth[key])
            if key == "misalignment":
                idx = tuple(np.array(FREE[cal.model]).T)
                lo, hi, t = lo[idx], hi[idx], t[idx]
            hits[key] += list((lo <= t) & (t <= hi))
    return {k: float(np.mean(v)) for k, v in hits.items()}


@pytest.mark.slow
def test_coverage_of_90_percent_intervals_over_100_sessions():
    """100 accelerometer sessions, n = 150, 200 steps: each group (300 intervals) covers 90 % ± 6 %."""
    cov = _coverage("accel", 100, 150, 200, 1000)
    for key, value in cov.items():
        assert 0.84 <= value <= 0.96, (key, value)


@pytest.mark.slow
def test_coverage_of_90_percent_intervals_magnetometer():
    cov = _coverage("mag", 100, 200, 300, 2000)
    for key, value in cov.items():
        assert 0.84 <= value <= 0.96, (key, value)


# ---------------------------------------------------------------------------
# significance and model comparison
# ---------------------------------------------------------------------------

def _truth_with_misalignment(deg, seed):
    rng = np.random.default_rng(seed)
    k = 16384 * (1 + rng.uniform(-0.03, 0.03, 3))
    m = np.eye(3)
    m[1, 0], m[2, 0], m[2, 1] = np.deg2rad(deg) * np.array([1, -1, 1])
    theta = _model.theta_from(rng.uniform(-400, 400, 3), m / k[None, :], "triangular")
    d = _model.derived(theta, "triangular", np)
    return {**{key: np.asarray(v) for key, v in d.items()}, "theta": theta, "model": "triangular"}


def test_one_degree_misalignment_is_significant():
    s = simulate("accel", n=2000, noise=0.01, seed=31, truth=_truth_with_misalignment(1.0, 31))
    cal = _fit(s.readings, samples=400)
    sig = cal.significance
    assert sig["loo"]["supported"] and sig["loo"]["elpd_diff"] > 2 * sig["loo"]["se"]
    for term in ("misalignment yx", "misalignment zx", "misalignment zy"):
        assert sig["terms"][term]["hdi_excludes_0"] and sig["terms"][term]["p_sign"] > 0.999
    assert any("misalignment terms are supported: elpd difference" in line for line in sig["sentences"])


@pytest.mark.slow
def test_zero_misalignment_is_not_significant_in_90_percent_of_seeds():
    verdicts = []
    for seed in range(10):
        s = simulate("accel", n=150, noise=0.01, seed=300 + seed, misalignment_deg=0.0)
        cal = _fit(s.readings, samples=200)
        verdicts.append(cal.significance["loo"]["supported"])
    assert sum(verdicts) <= 1, verdicts
    assert any("not supported" in line for line in cal.significance["sentences"])


# ---------------------------------------------------------------------------
# robust likelihood, partial coverage
# ---------------------------------------------------------------------------

def test_robust_likelihood_keeps_the_offset_with_5_percent_outliers():
    s = simulate("accel", n=2000, noise=0.01, seed=5)
    r = s.readings.copy()
    rng = np.random.default_rng(5)
    bad = rng.choice(len(r), size=len(r) // 20, replace=False)  # 5 % gross outliers: motion along +x
    r[bad] += np.array([1.0, 0.3, 0.0]) * rng.uniform(0.3, 0.6, (len(bad), 1)) * s.truth["scale"]
    z = {}
    for robust in (False, True):
        post = _fit(r, samples=300, robust=robust, compare=False).posterior
        z[robust] = np.abs(post["offset"]["mean"] - s.truth["offset"]) / post["offset"]["sd"]
        assert post["likelihood"]["kind"] == ("student-t" if robust else "gaussian")
    assert np.all(z[True] < 3), z[True]
    assert np.any(z[False] > 3), z[False]


def _shape_error(offset, matrix, truth):
    """Largest | |c| − 1 | in % over the whole sphere of directions (not only the covered part)."""
    raw = distort(directions(4000, "full", np.random.default_rng(99)), truth)
    c = _model.apply(raw, offset, matrix)
    return 100 * float(np.max(np.abs(np.linalg.norm(c, axis=1) - 1)))


def test_band_session_stays_finite_and_names_what_the_prior_decides():
    s = simulate("accel", n=1000, noise=0.01, coverage="band", seed=2)
    cal = _fit(s.readings, samples=300, compare=False)
    assert not cal.converged or cal.undetermined  # least squares runs off
    post = cal.posterior
    for key in KEYS:
        assert np.all(np.isfinite(post[key]["mean"])) and np.all(np.isfinite(post[key]["sd"]))
    assert post["from_prior"], "a 15° band cannot determine everything"
    assert "comes from the prior, not the data" in cal.summary()
    assert 0.5 < float(np.mean(post["scale"]["mean"])) / 16384 < 2  # not run off


@pytest.mark.slow  # a statistic of sampled chains: the posterior's shape error against least squares', two seeds (CI runs it: make test-slow)
def test_cap_session_posterior_no_worse_than_least_squares_from_the_truth():
    """The issue's check: magnetometer-like cap session with 8 % soft iron (a prior that conflicts with the data
    would move the estimate far along the direction the cap does not determine)."""
    from bayescal.fitting import nlls

    for seed in (0, 1):
        s = simulate("mag", n=1000, noise=0.01, coverage="cap", soft_iron=0.08, seed=seed)
        cal = _fit(s.readings, sensor="mag", samples=400, compare=False)
        post = cal.posterior
        good = nlls.solve(s.readings, 1.0, cal.model, s.truth["theta"])  # least squares from a good start
        err_ls = _shape_error(good.theta[:3], _model.matrix(good.theta, cal.model, np), s.truth)
        err_post = _shape_error(post["offset"]["mean"], post["matrix"]["mean"], s.truth)
        assert err_post <= err_ls + 0.5, (seed, err_post, err_ls)
        assert np.all(np.isfinite(post["offset"]["sd"]))


# ---------------------------------------------------------------------------
# real data: split halves (item 4)
# ---------------------------------------------------------------------------

RECORDINGS = [  # (file, sensor, full coverage of the sphere)
    ("ckexplorer-accmag/acc_log.csv", "accel", False),
    ("ckexplorer-accmag/acc_mag_log.csv", "accel", True),
    ("ckexplorer-accmag/acc_mag_log.csv", "mag", True),
    ("sunsided-mpu6050-hmc5883l/set1_tilt-sphere_hmc5883l_compass_derived.csv", "mag", False),
    ("sunsided-mpu6050-hmc5883l/set1_tilt-sphere_mpu6050_accelerometer_derived.csv", "accel", False),
    ("sunsided-mpu6050-hmc5883l/set2_full-sphere_hmc5883l_compass_derived.csv", "mag", True),
    ("sunsided-mpu6050-hmc5883l/set2_full-sphere_mpu6050_accelerometer_derived.csv", "accel", True),
    ("tomisuarez-qmc5883l/filtered_raw_data.csv", "mag", True),
    ("tomisuarez-qmc5883l/noisy_raw_data.csv", "mag", True),
]


def _recording(rel, sensor):
    path = REAL / rel
    if not path.exists():
        pytest.skip(f"real recording {rel} not present")
    return read_readings(path).data(sensor)


def split_halves(steps, dependence="auto", recordings=RECORDINGS):
    """Per recording: offsets of the two halves, their posterior sd, and the z-scores of the difference."""
    out = []
    for rel, sensor, full in recordings:
        r = _recording(rel, sensor)
        h = len(r) // 2
        halves = [_fit(part, sensor=sensor, samples=steps, compare=False, dependence=dependence).posterior
                  for part in (r[:h], r[h:])]
        a, b = halves
        z = (a["offset"]["mean"] - b["offset"]["mean"]) / np.hypot(a["offset"]["sd"], b["offset"]["sd"])
        out.append({"recording": f"{rel}:{sensor}", "full": full, "z": z, "halves": halves})
    return out


def test_real_data_split_halves_hardest_recordings():
    """Fast version: the two sunsided magnetometer recordings, the worst under an i.i.d. likelihood (z up to 47
    and 32) and the hardest after the model checks (measured max 2.6 and 3.5): no z-score above 4.5."""
    results = split_halves(150, recordings=[r for r in RECORDINGS if "hmc5883l" in r[0]])
    for r in results:
        assert np.max(np.abs(r["z"])) <= 4.5, (r["recording"], np.round(r["z"], 2))
        assert all(h["likelihood"]["weight"] < 1 for h in r["halves"]), r["recording"]


@pytest.mark.slow
def test_real_data_split_halves_agree_within_their_uncertainty():
    """All nine recordings: RMS of the offset z-scores over recordings and axes ≤ 1.5, none above 4.5.

    Measured: RMS 1.25, max 3.5 (with ``dependence="iid"``: RMS 15.0, max 46.8)."""
    results = split_halves(steps=150)
    z = np.concatenate([r["z"] for r in results])
    assert math.sqrt(np.mean(z ** 2)) <= 1.5, [(r["recording"], np.round(r["z"], 2)) for r in results]
    assert np.max(np.abs(z)) <= 4.5, [(r["recording"], np.round(r["z"], 2)) for r in results]
    for r in results:  # the model checks are what makes them honest
        assert all(h["likelihood"]["weight"] < 1 for h in r["halves"]), r["recording"]


@pytest.mark.slow
def test_real_data_full_coverage_offsets_stay_below_one_percent_of_the_field():
    """The recordings that cover the sphere: the whole recording's offset sd below 1 % of the field."""
    for rel, sensor, full in RECORDINGS:
        if not full:
            continue
        post = _fit(_recording(rel, sensor), sensor=sensor, samples=300, compare=False).posterior
        sd_percent = 100 * np.max(post["offset"]["sd"]) / np.mean(post["scale"]["mean"])
        assert sd_percent < 1.0, (rel, sensor, sd_percent)


@pytest.mark.slow
def test_real_data_iid_likelihood_is_overconfident():
    """Without the model checks the same split halves disagree by many standard deviations."""
    z = np.concatenate([r["z"] for r in split_halves(steps=150, dependence="iid")])
    assert np.max(np.abs(z)) > 10


# ---------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def session_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("post") / "accel.csv"
    simulate("accel", n=2000, noise=0.01, seed=41).to_csv(path)
    return path


def test_cli_fit_samples_table_json_and_chain(session_csv, tmp_path, capsys):
    import arviz as az

    out, chain = tmp_path / "cal.json", tmp_path / "chain.nc"
    code = main(["fit", str(session_csv), "--samples", "200", "--seed", "3", "--out", str(out), "--chain", str(chain)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "94% HDI" in captured.out and "ess_bulk" in captured.out and "r_hat" in captured.out
    assert "significance: the misalignment terms are" in captured.out
    assert "it/s" not in captured.err  # no progress bar when stdout is not a terminal
    data = json.loads(out.read_text())
    assert data["posterior"]["steps"] == 200 and np.shape(data["posterior"]["offset"]["sd"]) == (3,)
    assert "loo" in data["significance"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tree = az.from_netcdf(chain)
    assert tree["posterior"]["offset"].shape[-1] == 3


def test_cli_robust_prior_walkers(session_csv, tmp_path, capsys):
    prior = tmp_path / "prior.toml"
    prior.write_text("scale_sd = 0.02\nnominal_scale = 16384\n")
    code = main(["fit", str(session_csv), "--samples", "200", "--robust", "--prior", str(prior), "--walkers", "30",
                 "--quiet", "--json", "--ess", "0"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    post = json.loads(captured.out)["posterior"]
    assert post["likelihood"]["kind"] == "student-t" and post["walkers"] == 30
    assert post["steps"] == 200 and post["ess_target"] is None  # --ess 0: every step
    assert post["prior"]["scale_sd"] == 0.02 and post["prior"]["nominal_scale"] == [16384.0] * 3


@pytest.mark.parametrize("argv,message", [
    (["--walkers", "20"], "--walkers needs --samples"),
    (["--robust"], "--robust needs --samples"),
    (["--samples", "5"], "--samples must be at least 20"),
    (["--ess", "400"], "--ess needs --samples"),
    (["--samples", "100", "--ess", "5"], "--ess 5: give 0 (run every step) or at least 20"),
    (["--samples", "100", "--prior", "missing.toml"], "no such prior file"),
    (["--samples", "100", "--chain", "chain.txt"], "give the file a .nc name"),
])
def test_cli_posterior_option_errors(session_csv, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code = main(["fit", str(session_csv), *argv])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_sampling_stops_at_the_target_ess_and_runs_every_step_without_one():
    """--ess (default 400): fewer steps than the cap, every parameter's ess_bulk at the target and r_hat below
    1.01; --ess 0: every one of the N steps."""
    s = simulate("mag", n=1500, noise=0.01, seed=8)
    post = _fit(s.readings, sensor="mag", samples=1500, compare=False).posterior
    assert post["steps"] < 1500, post["steps"]
    for key in KEYS:
        e, rh = np.asarray(post[key]["ess_bulk"], dtype=float), np.asarray(post[key]["r_hat"], dtype=float)
        free = np.isfinite(e)
        assert np.all(e[free] >= 400) and np.all(rh[free] < 1.01), key
    assert post["sigma"]["ess_bulk"] >= 400
    every = _fit(s.readings, sensor="mag", samples=300, ess=0, compare=False).posterior
    assert every["steps"] == every["max_steps"] == 300 and every["ess_target"] is None
