"""The model, the paper's OLS, the optimistix fit and its standard errors."""

import numpy as np
import pytest

import bayescal
from bayescal import model
from bayescal.fitting import ols
from bayescal.sim.sensor import simulate


def _z(cal, truth, key):
    sd = np.asarray(cal.uncertainty[key])
    diff = np.asarray(getattr(cal, key)) - np.asarray(truth[key])
    free = sd > 0
    return np.abs(diff[free] / sd[free])


@pytest.mark.parametrize("sensor,gauge", [("accel", "triangular"), ("accel", "diagonal"), ("mag", "symmetric"),
                                          ("accel", "symmetric")])
def test_recovery_within_4_standard_errors(sensor, gauge):
    """n = 2000, noise 1 % of F, full coverage: every parameter within 4 SE, residual within 10 % of the noise."""
    for seed in range(3):
        s = simulate(sensor, n=2000, noise=0.01, coverage="full", model=gauge, seed=seed)
        cal = bayescal.fit(s.readings, sensor=sensor, model=gauge)
        assert cal.converged and not cal.undetermined
        for key in ("offset", "scale", "misalignment"):
            z = _z(cal, s.truth, key)
            assert np.all(z < 4), (key, z)
        assert abs(cal.quality["residual_percent"] - 1.0) < 0.1
        assert cal.quality["residual_percent_raw"] > cal.quality["residual_percent"]


def test_result_shapes_and_relations():
    s = simulate("accel", n=500, seed=3)
    cal = bayescal.fit(s.readings, sensor="accel")
    assert cal.offset.shape == (3,) and cal.scale.shape == (3,)
    assert cal.misalignment.shape == (3, 3) and cal.matrix.shape == (3, 3)
    np.testing.assert_allclose(cal.matrix, cal.misalignment @ np.diag(1 / cal.scale), rtol=1e-12)
    for key in ("offset", "scale", "misalignment", "matrix"):
        assert np.shape(cal.uncertainty[key]) == np.shape(getattr(cal, key))
    # entries fixed by the triangular gauge have standard error 0
    m_sd = cal.uncertainty["misalignment"]
    assert np.all(np.diag(m_sd) == 0) and m_sd[0, 1] == 0 and m_sd[0, 2] == 0 and m_sd[1, 2] == 0
    assert m_sd[1, 0] > 0 and m_sd[2, 0] > 0 and m_sd[2, 1] > 0
    c = cal.apply(s.readings)
    assert abs(np.mean(np.linalg.norm(c, axis=1)) - 1.0) < 1e-3


def test_gauges_agree_on_the_identifiable_part():
    s = simulate("mag", n=1500, seed=4)
    cals = {g: bayescal.fit(s.readings, sensor="mag", model=g, residual="radial") for g in ("triangular", "symmetric")}
    ata = [c.matrix.T @ c.matrix for c in cals.values()]
    np.testing.assert_allclose(ata[0], ata[1], rtol=1e-7)
    np.testing.assert_allclose(cals["triangular"].offset, cals["symmetric"].offset, rtol=1e-8)


def test_theta_from_round_trip():
    rng = np.random.default_rng(0)
    a = np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    b = rng.normal(size=3)
    for gauge in ("triangular", "symmetric"):
        th = model.theta_from(b, a, gauge)
        a2 = model.matrix(th, gauge)
        np.testing.assert_allclose(a2.T @ a2, a.T @ a, rtol=1e-12, atol=1e-12)


def test_paper_ols_matches_truth_on_axis_aligned_full_cloud():
    """Exact (to the noise) when the cloud is balanced; within the sampling error of the mean otherwise."""
    from bayescal.sim.sensor import directions, distort, random_truth

    rng = np.random.default_rng(5)
    truth = random_truth("accel", rng, model="diagonal")
    u = directions(2500, "full", rng)
    u = np.vstack([u, -u])  # balanced: the mean of the directions is exactly 0
    raw = distort(u + rng.normal(0, 0.002, u.shape), truth)
    b, a = ols.paper_ols(raw)
    k = 1 / np.diag(a)
    assert np.allclose(a, np.diag(np.diag(a)))
    np.testing.assert_allclose(b, truth["offset"], atol=0.0005 * 16384)  # 0.05 % of 1 g
    np.testing.assert_allclose(k, truth["scale"], rtol=1e-3)

    s = simulate("accel", n=5000, noise=0.002, coverage="full", model="diagonal", seed=5)
    b, a = ols.paper_ols(s.readings)
    sd_mean = np.mean(s.truth["scale"]) / np.sqrt(3 * len(s.readings))  # sd of the mean of a uniform sphere
    assert np.all(np.abs(b - s.truth["offset"]) < 4 * sd_mean)
    np.testing.assert_allclose(1 / np.diag(a), s.truth["scale"], rtol=0.02)


def test_paper_ols_is_biased_on_rotated_or_partial_clouds():
    """The documented limitation: a rotated soft iron or a cap pulls the paper's OLS off; the full model is not."""
    rot = simulate("mag", n=3000, noise=0.005, coverage="full", model="symmetric", soft_iron=0.15, seed=6)
    b, a = ols.paper_ols(rot.readings)
    paper_res = np.std(np.linalg.norm(model.apply(rot.readings, b, a), axis=1) - 1)
    full = bayescal.fit(rot.readings, sensor="mag")
    full_res = full.quality["residual_percent"] / 100
    assert paper_res > 3 * full_res  # the axis-aligned model cannot undo rotated soft iron

    cap = simulate("accel", n=3000, noise=0.005, coverage="cap", model="diagonal", seed=7)
    b, a = ols.paper_ols(cap.readings)
    offset_err = np.abs(b - cap.truth["offset"]) / np.mean(cap.truth["scale"])
    assert offset_err[2] > 0.2  # the mean of a cap is far from the centre: > 20 % of 1 g along z


def test_algebraic_fit_recovers_general_ellipsoid():
    s = simulate("mag", n=3000, noise=0.002, seed=8)
    b, a = ols.algebraic_fit(s.readings)
    np.testing.assert_allclose(b, s.truth["offset"], atol=0.01 * 333)
    np.testing.assert_allclose(a.T @ a, s.truth["matrix"].T @ s.truth["matrix"], rtol=0.02)


def test_agrees_with_scipy_least_squares():
    from scipy.optimize import least_squares

    for sensor, gauge in [("accel", "triangular"), ("mag", "symmetric"), ("accel", "diagonal")]:
        s = simulate(sensor, n=1000, seed=9, model=gauge)
        cal = bayescal.fit(s.readings, sensor=sensor, model=gauge, residual="radial")
        start = model.theta_from(*ols.paper_ols(s.readings), gauge)
        ref = least_squares(lambda t: model.residuals(t, s.readings, 1.0, gauge), start, method="lm",
                            x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
        np.testing.assert_allclose(cal.theta, ref.x, rtol=1e-6, atol=1e-9)


def test_cap_session_names_undetermined_parameters_or_is_right():
    """On a cap either every parameter is within 4 SE of the truth, or the result names the undetermined ones."""
    for sensor in ("accel", "mag"):
        for seed in range(3):
            s = simulate(sensor, n=2000, noise=0.01, coverage="cap", seed=seed)
            cal = bayescal.fit(s.readings, sensor=sensor)
            named = set(cal.undetermined)
            for key, label in (("offset", "offset"), ("scale", "scale")):
                z = _z(cal, s.truth, key)
                for ax, zi in zip("xyz", z):
                    assert zi < 4 or f"{ax}-{label}" in named, (sensor, seed, key, ax, zi, named)
            if named:
                assert "does not determine" in cal.summary()


def test_laplace_standard_errors_match_the_spread_over_seeds():
    """The Laplace SE describes the scatter of the estimate over repeated sessions (within 25 %)."""
    est, se = [], []
    truth = simulate("accel", n=300, seed=100).truth
    for seed in range(60):
        s = simulate("accel", n=300, noise=0.01, seed=seed, truth=truth)
        cal = bayescal.fit(s.readings, sensor="accel")
        est.append(np.r_[cal.offset, cal.scale])
        se.append(np.r_[cal.uncertainty["offset"], cal.uncertainty["scale"]])
    ratio = np.std(est, axis=0) / np.mean(se, axis=0)
    assert np.all(np.abs(ratio - 1) < 0.25), ratio


def test_deterministic():
    s = simulate("mag", n=800, seed=11)
    a = bayescal.fit(s.readings, sensor="mag")
    b = bayescal.fit(s.readings, sensor="mag")
    assert np.array_equal(a.theta, b.theta)


def test_bad_readings_get_clear_errors():
    from bayescal.errors import InputError

    s = simulate("accel", n=200, seed=12)
    with pytest.raises(InputError, match="at least 10"):
        bayescal.fit(s.readings[:9])
    with pytest.raises(InputError, match="identical"):
        bayescal.fit(np.ones((50, 3)))
    flat = s.readings.copy()
    flat[:, 2] = 7.0
    with pytest.raises(InputError, match="plane: rotate the sensor about a second axis"):
        bayescal.fit(flat)
    line = np.outer(np.linspace(-1, 1, 50), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="line"):
        bayescal.fit(line)
    nan = s.readings.copy()
    nan[5, 1] = np.nan
    with pytest.raises(InputError, match="NaN"):
        bayescal.fit(nan)
    with pytest.raises(InputError, match="unknown sensor"):
        bayescal.fit(s.readings, sensor="gyro")
    with pytest.raises(ValueError, match="unknown model"):
        bayescal.fit(s.readings, model="cubic")


def test_what_the_cli_writes_the_library_produces(tmp_path):
    """``bayescal fit FILE --lat .. --lon ..`` (a timed accelerometer with pauses, a magnetometer) writes
    exactly what ``bayescal.fit(..., location=, t=)`` returns: the same file, the same report."""
    import bayescal
    from bayescal.cli.main import main
    from bayescal.readings.formats import read_readings
    from bayescal.sim.pair import simulate_pair

    place = {"lat": 48.1, "lon": 11.6, "alt_m": 520.0, "date": "2026-03-01"}
    csv = simulate_pair(seed=31, pauses=12, rotation_deg=2.0).to_csv(tmp_path / "timed.csv")
    readings = read_readings(csv)
    for sensor in ("accel", "mag"):
        out = tmp_path / f"{sensor}.json"
        assert main(["fit", str(csv), "--sensor", sensor, "--lat", "48.1", "--lon", "11.6", "--alt", "520",
                     "--date", "2026-03-01", "--out", str(out)]) == 0
        cal = bayescal.fit(readings.data(sensor), sensor=sensor, location=place, t=readings.time,
                           lines=readings.lines, rails=readings.rails(sensor), source=str(csv))
        assert cal == bayescal.load(out)
        assert cal.reference["model"]["edition"].startswith("WMM")
        assert cal.field_unit == ("m/s^2" if sensor == "accel" else "uT")
        if sensor == "accel":
            assert cal.static["poses"] == 12 and cal.n == 12 and "static poses: 12 detected (time)" in cal.summary()
        else:
            assert cal.static is None and cal.n == readings.n
