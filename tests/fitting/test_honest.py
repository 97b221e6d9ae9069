"""Honest by default on any coverage.

The default point fit is the posterior mode of the geometric residual with a checked Laplace
covariance; every calibration gets a verdict; data that cannot give a calibration give none.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import bayescal
from bayescal import model as _model
from bayescal.cli.main import main
from bayescal.sim.sensor import MAG_LSB_PER_FIELD, random_truth, simulate

CAP_DEG = math.degrees(math.acos(0.3))  # directions with z > 0.3: the 72.5° cap


def cap_session(sensor: str, seed: int, n: int = 1000, noise: float = 0.01):
    """The issue's cap session: noise 1 % of F in the raw readings, soft iron / misalignment, hard iron
    (1.5, −0.8, 2.2) F for the magnetometer."""
    rng = np.random.default_rng(1000 + seed)
    truth = random_truth(sensor, rng)
    if sensor == "mag":
        gauge = "symmetric"
        theta = _model.theta_from(np.array([1.5, -0.8, 2.2]) * MAG_LSB_PER_FIELD, truth["matrix"], gauge)
        truth = {**{k: np.asarray(v) for k, v in _model.derived(theta, gauge, np).items()}, "theta": theta,
                 "model": gauge}
    return simulate(sensor, n=n, noise=noise, coverage="cap", cap_deg=CAP_DEG, seed=seed, truth=truth,
                    noise_in="raw")


def field_error(offset, a, truth, m: int = 4000) -> float:
    """RMS over the whole sphere of (|c| − F)/F for the true field applied through the estimate (gauge-free)."""
    rng = np.random.default_rng(7)
    u = rng.normal(size=(m, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    raw = truth["offset"] + u @ np.linalg.inv(truth["matrix"]).T
    c = (raw - offset) @ np.asarray(a).T
    return 100 * math.sqrt(np.mean((np.linalg.norm(c, axis=1) - 1) ** 2))


def crlb_field_error(session) -> float:
    """The RMS field error over the sphere that the Cramér–Rao bound of this session's geometry implies."""
    from bayescal.fitting.verdict import predicted_field_error
    from benchmarks import crlb

    t = session.truth
    theta = _model.theta_from(t["offset"], t["matrix"], "triangular")
    sigma = session.noise * float(np.mean(t["scale"]))  # raw-reading noise, counts
    info = crlb.information(theta, session.directions, 1.0, sigma)
    return predicted_field_error(theta, crlb.inverse(info), "triangular")


def _cap_results(sensor, seeds, radial: bool = False):
    """RMS field error of the default fit, the Cramér–Rao-implied RMS, the 95 % interval coverage (and the RMS
    field error of the radial least squares, with ``radial``)."""
    errs, bounds, hits, radial_errs = [], [], [], []
    for seed in seeds:
        s = cap_session(sensor, seed)
        cal = bayescal.fit(s.readings, sensor=sensor)
        assert cal.converged, seed
        if radial:
            rad = bayescal.fit(s.readings, sensor=sensor, residual="radial")
            radial_errs.append(field_error(rad.offset, rad.matrix, s.truth))
        errs.append(field_error(cal.offset, cal.matrix, s.truth))
        bounds.append(crlb_field_error(s))
        truth_theta = _model.theta_from(s.truth["offset"], s.truth["matrix"], cal.model)
        sd = np.sqrt(np.diag(cal.cov))
        hits.append(np.abs(cal.theta - truth_theta) <= 1.96 * sd)
    rms = lambda x: math.sqrt(np.mean(np.square(x)))  # noqa: E731
    out = rms(errs), rms(bounds), float(np.mean(hits))
    return out + (rms(radial_errs),) if radial else out


@pytest.mark.parametrize("sensor", ["mag", "accel"])
def test_cap_sessions_fast_subset(sensor):
    """6 seeds: RMS field error within 1.2× the Cramér–Rao-implied value, 95 % intervals cover ≥ 85 %."""
    err, bound, cover = _cap_results(sensor, range(6))
    assert err <= 1.2 * bound, (err, bound)
    assert cover >= 0.85, cover


@pytest.mark.slow
@pytest.mark.parametrize("sensor", ["mag", "accel"])
def test_cap_sessions_20_seeds(sensor):
    """20 seeds: RMS field error within 1.2× the Cramér–Rao-implied value, 95 % intervals cover ≥ 90 % pooled,
    and the radial least squares on the same sessions at least 5× worse (measured, magnetometer: 0.77 % against
    0.99 % implied, coverage 98 %, radial 11.5 %; accelerometer: 0.76 % against 0.98 %, 99 %, radial 10.9 %)."""
    err, bound, cover, radial = _cap_results(sensor, range(20), radial=True)
    assert err <= 1.2 * bound, (err, bound)
    assert cover >= 0.90, cover
    assert radial >= 5 * err, (radial, err)


def test_radial_residual_is_biased_on_the_cap_and_the_default_is_not():
    s = cap_session("mag", 3)
    radial = bayescal.fit(s.readings, sensor="mag", residual="radial")
    geometric = bayescal.fit(s.readings, sensor="mag")
    e_rad = field_error(radial.offset, radial.matrix, s.truth)
    e_geo = field_error(geometric.offset, geometric.matrix, s.truth)
    assert e_rad > 4 * e_geo, (e_rad, e_geo)
    assert geometric.to_json()["objective"]["residual"] == "geometric"
    assert radial.to_json()["objective"]["residual"] == "radial"
    assert geometric.to_json()["objective"]["prior"]["offset_sd"] == 5.0


def test_geometric_jacobian_matches_autodiff():
    import jax
    import jax.numpy as jnp

    from bayescal.fitting import geometric

    rng = np.random.default_rng(0)
    r = jnp.asarray(rng.normal(size=(50, 3)))
    for gauge, theta in (("symmetric", [0.1, -0.2, 0.05, 1.1, 0.05, -0.02, 0.9, 0.03, 1.0]),
                         ("triangular", [0.1, -0.2, 0.05, 1.1, 0.9, 1.0, 0.02, -0.01, 0.03]),
                         ("diagonal", [0.1, -0.2, 0.05, 1.1, 0.9, 1.0])):
        th = jnp.asarray(theta)
        d, jac = geometric.distances_and_jacobian(th, r, gauge)
        auto = jax.jacfwd(lambda t: geometric.distances_and_jacobian(t, r, gauge)[0])(th)
        np.testing.assert_allclose(np.asarray(jac), np.asarray(auto), rtol=1e-9, atol=1e-12)
        # and the closed-form ∂A/∂θ the verdict's field error uses, also where couplings are exactly 0
        for t in (th, th.at[6:].set(0.0)):
            da = jax.jacfwd(lambda u: _model.matrix(u, gauge, jnp))(t)
            np.testing.assert_allclose(_model.matrix_derivative(np.asarray(t), gauge), np.asarray(da), rtol=1e-12,
                                       atol=1e-14)


# ---------------------------------------------------------------------------
# verdicts
# ---------------------------------------------------------------------------

def shaken_session(seed: int = 0, n: int = 3000, rate: float = 100.0, noise: float = 0.003, shake: float = 0.05):
    """A hand-turned accelerometer (a smooth path over the sphere, in time order) shaken while recorded:
    a 2–6 Hz specific force of ``shake`` g RMS on top of sensor noise ``noise`` g."""
    rng = np.random.default_rng(seed)
    truth = random_truth("accel", rng)
    t = np.arange(n) / rate
    u = np.empty((n, 3))  # a slow, smooth walk over the sphere: the board turned by hand
    x, vel = np.array([0.0, 0.0, 1.0]), np.zeros(3)
    for i in range(n):
        vel = 0.98 * vel + rng.normal(size=3) * 0.004
        x = x + vel
        x /= np.linalg.norm(x)
        u[i] = x
    motion = np.zeros((n, 3))
    for _ in range(4):
        f = rng.uniform(2, 6)
        motion += np.sin(2 * np.pi * f * t[:, None] + rng.uniform(0, 2 * np.pi, 3)) * rng.uniform(0.5, 1.5, 3)
    motion *= shake / np.sqrt(np.mean(np.sum(motion ** 2, axis=1)))
    c = u + motion + rng.normal(0, noise, (n, 3))
    return truth["offset"] + c @ np.linalg.inv(truth["matrix"]).T


def test_verdict_good_on_full_redo_when_shaken_not_good_on_band():
    full = bayescal.fit(simulate("mag", n=1500, noise=0.01, coverage="full", seed=5).readings, sensor="mag")
    assert full.quality["verdict"] == "good", full.quality["reasons"]
    assert full.quality["heading_error_deg"] < 1.0
    shaken = bayescal.fit(shaken_session(), sensor="accel")
    assert shaken.quality["verdict"] == "redo", shaken.quality["reasons"]
    assert any("sample-to-sample noise" in r for r in shaken.quality["reasons"])
    for sensor in ("accel", "mag"):
        band = bayescal.fit(simulate(sensor, n=1000, noise=0.01, coverage="band", seed=2).readings, sensor=sensor)
        assert band.quality["verdict"] != "good", (sensor, band.quality)
        assert band.quality["reasons"]
    # the same board, not shaken: good
    calm = bayescal.fit(shaken_session(shake=0.0), sensor="accel")
    assert calm.quality["verdict"] == "good", calm.quality["reasons"]


def test_verdict_rules_each():
    from bayescal.fitting.verdict import judge

    ok = dict(converged=True, sigma_fraction=0.01, noise_fraction=None, field_error=0.1, held=[], undetermined=[],
              coverage=0.95, heading_deg=0.3)
    assert judge(**ok) == ("good", [])
    assert judge(**{**ok, "converged": False})[0] == "redo"
    v, reasons = judge(**{**ok, "sigma_fraction": 0.08})
    assert v == "redo" and "residual 8.00 % of the field > 5 %" in reasons[0]
    v, reasons = judge(**{**ok, "noise_fraction": 0.002})
    assert v == "redo" and "5.0x the sample-to-sample noise" in reasons[0]
    v, reasons = judge(**{**ok, "field_error": 60.0})
    assert v == "redo" and "field error 60.00 % > 50 %" in reasons[0]
    assert judge(**{**ok, "field_error": 40.0})[0] == "limited"
    failed = {"pareto_k": 0.9, "threshold": 0.7,
              "escalated": {"method": "parametric bootstrap", "replicates": 100, "converged": 41, "used": False}}
    v, reasons = judge(**{**ok, "laplace": failed})
    assert v == "limited" and reasons == ["Laplace check: Pareto k 0.90 > 0.7 and only 41 of 100 bootstrap refits "
                                          "converged: the standard errors may be too small; run --samples N"]
    assert judge(**{**ok, "laplace": {**failed, "escalated": {**failed["escalated"], "used": True}}})[0] == "good"
    v, reasons = judge(**{**ok, "held": ["z-offset"], "coverage": 0.31})
    assert v == "limited" and reasons == ["z-offset held by the prior (prior share > 50 %)", "coverage 31 % < 60 %"]
    assert judge(**{**ok, "heading_deg": 3.0})[0] == "limited"
    assert judge(**{**ok, "field_error": 3.0})[0] == "limited"
    assert judge(**{**ok, "undetermined": ["x-scale"]})[0] == "limited"


def test_report_starts_with_the_verdict_and_json_has_it():
    cal = bayescal.fit(cap_session("mag", 0).readings, sensor="mag")
    first = cal.summary().splitlines()[0]
    assert first.startswith(f"verdict: {cal.quality['verdict']}") and "heading error" in first
    q = cal.to_json()["quality"]
    assert q["verdict"] in ("good", "limited", "redo") and isinstance(q["reasons"], list)
    assert set(q["motioncal"]) == {"gaps", "variance", "wobble", "fit_error"}
    assert math.isfinite(q["laplace_check"]["pareto_k"])


# ---------------------------------------------------------------------------
# refusals: exit 1 and no file, with and without --samples
# ---------------------------------------------------------------------------

def _write(path, rows, header="ax,ay,az"):
    np.savetxt(path, rows, delimiter=",", header=header, comments="", fmt="%.6f")
    return path


@pytest.fixture(scope="module")
def refused_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("refused")
    rng = np.random.default_rng(3)
    still = (np.array([0, 0, 1.0]) + rng.uniform(-0.012, 0.012, (1000, 3))) * 16384
    gauss_still = np.array([120.0, -40.0, 16384.0]) + rng.normal(size=(1000, 3)) * [40.0, 8.0, 3.0]
    constant = np.tile([12.0, -40.0, 16390.0], (200, 1))
    cap20 = simulate("mag", n=1000, noise=0.01, coverage="cap", cap_deg=20, seed=1).readings
    return {"still": _write(d / "still.csv", still), "still-gauss": _write(d / "still2.csv", gauss_still),
            "constant": _write(d / "constant.csv", constant),
            "cap20": _write(d / "cap20.csv", cap20, header="mx,my,mz")}


@pytest.mark.parametrize("case", ["still", "still-gauss", "constant", "cap20"])
@pytest.mark.parametrize("samples", [None, "300"])
def test_cannot_calibrate_exits_1_and_writes_nothing(refused_files, case, samples, tmp_path, capsys):
    out = tmp_path / "cal.json"
    argv = ["fit", str(refused_files[case]), "--out", str(out)] + (["--samples", samples, "--quiet"] if samples else [])
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 1, err
    assert not out.exists()
    assert err.count("\n") == 1 and "error" in err, err
    # and nothing on stdout as JSON either
    assert main(["fit", str(refused_files[case]), "--json"]) == 1
    stdout = capsys.readouterr().out
    assert "\"format\"" not in stdout


def test_still_board_message_says_what_to_do(refused_files, capsys):
    assert main(["fit", str(refused_files["still"])]) == 1
    err = capsys.readouterr().err
    assert "did not move" in err and "--prior" in err and "--model diagonal" in err


def test_a_large_still_board_is_refused_before_any_solve_by_the_check_beside_the_fit(monkeypatch):
    """From OVERLAP_ROWS readings the still-board check runs on the worker beside the fit's problems: the same refusal
    as a small session's, raised before any start is solved; and where the fit itself raises first, the refusal still
    wins for a still board (a moving board's error is its own)."""
    import threading

    from bayescal.errors import CannotCalibrate
    from bayescal.fitting import pointfit, sensor, verdict

    rng = np.random.default_rng(5)
    still = (np.array([0, 0, 1.0]) + rng.uniform(-0.012, 0.012, (sensor.OVERLAP_ROWS + 5000, 3))) * 16384
    where, solved = [], []
    real_structure, real_solved = verdict.ellipsoid_structure, pointfit._solved_starts
    monkeypatch.setattr(sensor, "ellipsoid_structure",
                        lambda r: where.append(threading.current_thread().name) or real_structure(r))
    monkeypatch.setattr(pointfit, "_solved_starts", lambda *a, **k: solved.append(1) or real_solved(*a, **k))
    with pytest.raises(CannotCalibrate, match="did not move") as large:
        bayescal.fit(still, sensor="accel", source="still.csv")
    assert where and where[0].startswith("bayescal-figures") and not solved
    with pytest.raises(CannotCalibrate) as small:
        bayescal.fit(still[:2000], sensor="accel", source="still.csv")
    assert str(large.value).split("(structure")[0] == str(small.value).split("(structure")[0]
    assert where[1] == threading.current_thread().name  # a small session's check: in line, as before

    def broken(*a, **k):
        raise ValueError("a fault in the fit")

    monkeypatch.setattr(pointfit.problem.Problem, "build", broken)
    with pytest.raises(CannotCalibrate, match="did not move"):
        bayescal.fit(still, sensor="accel")
    moving = simulate("accel", n=sensor.OVERLAP_ROWS + 5000, noise=0.01, seed=8).readings
    with pytest.raises(ValueError, match="a fault in the fit"):
        bayescal.fit(moving, sensor="accel")


def test_radial_flag_and_objective_in_the_file(tmp_path, capsys):
    path = tmp_path / "mag.csv"
    simulate("mag", n=800, noise=0.01, coverage="full", seed=4).to_csv(path)
    out = tmp_path / "cal.json"
    assert main(["fit", str(path), "--residual", "radial", "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["objective"] == {"residual": "radial", "estimate": "least squares", "prior": None}
    assert bayescal.Calibration.load(out).quality["verdict"] == data["quality"]["verdict"]
    assert capsys.readouterr().out.startswith("verdict: ")


def test_prior_without_samples_shapes_the_point_fit(tmp_path):
    """A board held level: with the datasheet sensitivity as a prior, the scales are no longer left open."""
    s = simulate("accel", n=1000, noise=0.01, coverage="band", seed=2)
    plain = bayescal.fit(s.readings, sensor="accel")
    informed = bayescal.fit(s.readings, sensor="accel", prior={"nominal_scale": 16384, "scale_sd": 0.03})
    assert informed.quality["field_error_percent"] < 0.5 * plain.quality["field_error_percent"]


def test_the_structure_is_the_least_squares_residual_of_the_whitened_quadric():
    """ellipsoid_structure takes its least squares by the normal equations (the residual as n − bᵀc): the RMS
    residual numpy's lstsq leaves on the same design, to 1e-10, for ellipsoids (full, a cap) and still clouds;
    a degenerate cloud (on a plane) goes to lstsq itself."""
    from bayescal.fitting.verdict import ellipsoid_structure
    from bayescal.sim.sensor import simulate

    def by_lstsq(r):
        x = r - r.mean(axis=0)
        w, v = np.linalg.eigh(np.cov(x.T))
        y = (x @ v) / np.sqrt(np.maximum(w, w.max() * 1e-12))
        d = np.column_stack([y * y, 2 * y[:, 0] * y[:, 1], 2 * y[:, 0] * y[:, 2], 2 * y[:, 1] * y[:, 2], y])
        c = np.linalg.lstsq(d, np.ones(len(r)), rcond=None)[0]
        return float(np.sqrt(np.mean((d @ c - 1) ** 2)))

    rng = np.random.default_rng(4)
    clouds = [simulate("accel", n=20_000, noise=0.01, seed=1).readings,
              simulate("mag", n=3000, noise=0.01, seed=2, coverage="cap").readings,
              rng.normal(size=(800, 3)) * [0.01, 0.02, 0.005] + [0, 0, 1],
              np.round(rng.normal(size=(400, 3)) * 3) + 100,
              np.c_[rng.normal(size=(300, 2)), np.zeros(300)]]
    got = [ellipsoid_structure(c) for c in clouds]
    np.testing.assert_allclose(got, [by_lstsq(c) for c in clouds], rtol=1e-10)
    assert got[0] < 0.05 and got[1] < 0.1 and min(got[2:]) > 0.4
