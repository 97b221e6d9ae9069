"""The posterior of the joint accelerometer + magnetometer fit (``fit --sensor both --samples N``).

Fixed seeds. Tolerances: posterior means within 4 posterior sd of the truth; posterior sd of the rotation
components and the dip within 0.6-1.6 of the joint Laplace sd (full coverage: the posterior is close to
Gaussian, so the two should agree); r_hat < 1.02 for the alignment after 800 steps of 54 walkers (measured
about 1.005; the report's own warning threshold is 1.01).
"""

import json
import time
from pathlib import Path

import numpy as np
import pytest

from bayescal.calibration import PairCalibration
from bayescal.cli.main import main
from bayescal.errors import InputError, NotConverged
from bayescal.pair.align import rotation_vector
from bayescal.pair.joint import fit_pair
from bayescal.pair.posterior import pair_priors, sample_pair
from bayescal.sim.pair import simulate_pair

REAL = Path(__file__).resolve().parents[3] / "shared" / "realdata" / "ckexplorer-accmag" / "acc_mag_log.csv"
STATS = ("mean", "sd", "hdi_low", "hdi_high", "ess_bulk", "r_hat")
N = 600


@pytest.fixture(scope="module")
def session():
    return simulate_pair(n=N, seed=11, rotation_deg=3.0, dip_deg=62.0)


def _sampled(session, steps):
    cal = fit_pair(session.accel, session.mag)
    t0 = time.perf_counter()
    sample_pair(cal, steps, seed=1, progress=False)
    return cal, time.perf_counter() - t0


@pytest.fixture(scope="module")
def sampled(session):
    """300 steps: the file's keys and values (the posterior's statistics at 800 steps are the slow test)."""
    return _sampled(session, 300)


@pytest.mark.slow  # a statistic of a sampled chain: z-scores and sd ratios at 800 steps (CI runs it: make test-slow)
def test_posterior_recovers_rotation_and_dip_with_laplace_sized_sd(session, capsys):
    cal, wall = _sampled(session, 800)
    al, post = cal.alignment, cal.posterior
    # the truth as a left perturbation of the least-squares R (what the Laplace rotation_sd_deg is the sd of)
    truth = np.degrees(rotation_vector(session.truth["rotation"] @ al.rotation.T))
    d = post["rotation_perturbation_deg"]
    z_rot = (d["mean"] - truth) / d["sd"]
    ratio_rot = d["sd"] / al.rotation_sd_deg
    dip = post["dip_deg"]
    z_dip = (dip["mean"] - 62.0) / dip["sd"]
    ratio_dip = dip["sd"] / al.dip_sd_deg
    with capsys.disabled():
        print(f"\njoint posterior ({N} pairs, 54 x 800, {wall:.1f} s): rotation z {np.round(z_rot, 2)}, "
              f"sd/Laplace {np.round(ratio_rot, 3)}; dip z {z_dip:.2f}, sd/Laplace {ratio_dip:.3f}; "
              f"r_hat max {max(np.max(d['r_hat']), dip['r_hat']):.4f}")
    assert np.all(np.abs(z_rot) <= 4), z_rot
    assert abs(z_dip) <= 4, z_dip
    assert np.all((ratio_rot > 0.6) & (ratio_rot < 1.6)), ratio_rot
    assert 0.6 < ratio_dip < 1.6, ratio_dip
    assert np.all(np.asarray(d["r_hat"]) < 1.02) and dip["r_hat"] < 1.02
    # the rotation vector of R itself: its mean within 4 sd of the true rotation vector
    rv = post["rotation_vector_deg"]
    assert np.all(np.abs(rv["mean"] - session.truth["rotation_vector_deg"]) <= 4 * rv["sd"])
    # R·A_m: 4 sd of the truth, and its posterior sd of the size of the delta-method one
    rm = post["mag_matrix_in_accel_frame"]
    true_rm = session.truth["rotation"] @ session.truth["mag"]["matrix"]
    assert np.all(np.abs(rm["mean"] - true_rm) <= 4 * rm["sd"] + 1e-12)
    lap = np.asarray(al.rm_sd)
    assert np.all((rm["sd"] > 0.6 * lap) & (rm["sd"] < 1.6 * lap))
    assert not post["undetermined"] and post["converged"]


def test_posterior_keys_values_and_sensor_summaries(session, sampled):
    cal, _ = sampled
    post = cal.posterior
    for key, shape in (("rotation_vector_deg", (3,)), ("rotation_perturbation_deg", (3,)), ("rotation", (3, 3)),
                       ("dip_deg", ()), ("mag_matrix_in_accel_frame", (3, 3)), ("invariant_sigma", ()),
                       ("offset", (3,)), ("scale", (3,)), ("misalignment", (3, 3)), ("matrix", (3, 3)), ("sigma", ())):
        for s in STATS:
            assert np.shape(post[key][s]) == shape, (key, s)
    for key in ("offset", "scale", "misalignment", "matrix", "sigma"):
        assert key in post["accel"]
    # the calibration's values stay the least-squares ones; the posterior is beside them
    acc = cal.accel
    assert acc.posterior["joint"] and cal.mag.posterior["joint"]
    for c, src in ((acc, post["accel"]), (cal.mag, post)):
        sd = c.uncertainty["offset"]
        assert np.all(np.abs(src["offset"]["mean"] - c.offset) < 0.5 * sd)
        truth = session.truth["accel" if c is acc else "mag"]
        assert np.all(np.abs(src["offset"]["mean"] - truth["offset"]) <= 4 * src["offset"]["sd"])
    # noise scales: the simulated sds (fractions of the field)
    assert post["accel"]["sigma"]["mean"] == pytest.approx(session.noise_accel * acc.field, rel=0.15)
    assert post["sigma"]["mean"] == pytest.approx(session.noise_mag * cal.mag.field, rel=0.15)
    assert post["walkers"] == 54 and post["prior"]["alignment"].startswith("flat")
    # the DataTree
    idata = cal.draws
    draws = idata["posterior"]
    assert draws["rotation"].shape[:2] == (54, post["draws"] // 54)
    np.testing.assert_allclose(np.asarray(draws["dip_deg"]).mean(), post["dip_deg"]["mean"])
    # the file: posterior keys written, the in-memory ones not
    data = json.loads(json.dumps(cal.to_json()))
    assert "posterior" in data and "_idata" not in data and "_pair_posterior_lines" not in data
    assert data["posterior"]["dip_deg"]["sd"] == pytest.approx(post["dip_deg"]["sd"])
    assert "posterior" in data["accel"] and "posterior" in data["mag"]
    back = PairCalibration.from_json(data)
    np.testing.assert_allclose(back.alignment.rotation, cal.alignment.rotation)


def test_pair_priors_tables_and_shared_settings(tmp_path):
    a, m = pair_priors(None)
    assert a.coupling_sd == 0.05 and m.coupling_sd == 0.15
    a, m = pair_priors({"offset_sd": 3.0})
    assert a.offset_sd == m.offset_sd == 3.0 and m.scale_sd == 0.25
    f = tmp_path / "p.toml"
    f.write_text("[accel]\nnominal_scale = 16384\n[mag]\ncoupling_sd = 0.2\n")
    a, m = pair_priors(str(f))
    assert a.nominal_scale == (16384.0,) * 3 and m.coupling_sd == 0.2 and m.nominal_scale is None
    f.write_text("scale_sd = 0.1\n[mag]\ncoupling_sd = 0.2\n")
    with pytest.raises(InputError, match="cannot also hold 'scale_sd'"):
        pair_priors(str(f))


# -- command line ---------------------------------------------------------------------------------


def test_cli_fit_both_samples(tmp_path, capsys, session):
    import xarray as xr

    csv = session.to_csv(tmp_path / "pair.csv")
    out, chain = tmp_path / "cal.json", tmp_path / "chain.nc"
    rc = main(["fit", str(csv), "--sensor", "both", "--samples", "300", "--seed", "1", "--out", str(out),
               "--chain", str(chain), "--lat", "48.1", "--lon", "11.6", "--date", "2026-03-01"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    text = cap.out
    assert "posterior (emcee, joint accelerometer + magnetometer)" in text
    data = json.loads(out.read_text())
    post = data["posterior"]
    for key in ("rotation_vector_deg", "rotation", "dip_deg", "mag_matrix_in_accel_frame", "offset"):
        assert set(STATS) <= set(post[key])
    dsd = post["dip_deg"]["sd"]
    assert f"dip: posterior {post['dip_deg']['mean']:.3f} ± {dsd:.3f} deg" in text
    # with a location, the dip - model inclination line uses the posterior sd
    ref = data["reference"]
    assert ref["dip_minus_model_sd_source"] == "posterior"
    assert ref["dip_minus_model_sd_deg"] == pytest.approx(np.hypot(dsd, ref["model"]["inclination_sd_deg"] or 0.0))
    assert f"± {ref['dip_minus_model_sd_deg']:.3f} deg (posterior sd; Laplace" in text
    # the chain opens with xarray (netCDF DataTree)
    tree = xr.open_datatree(chain)
    assert {"dip_deg", "rotation", "accel_offset", "mag_matrix_in_accel_frame"} <= set(tree["posterior"].data_vars)
    assert "Traceback" not in cap.err


def test_cli_level_board_with_samples_is_refused(tmp_path, capsys):
    # a board kept level: both sensors' fits run off, so the alignment is undetermined; no posterior is sampled
    s = simulate_pair(n=N, seed=22, orientation="level", rotation_deg=4.0, dip_deg=65.6)
    csv = s.to_csv(tmp_path / "level.csv")
    out, chain = tmp_path / "level.json", tmp_path / "level.nc"
    rc = main(["fit", str(csv), "--sensor", "both", "--samples", "300", "--out", str(out), "--chain", str(chain)])
    cap = capsys.readouterr()
    assert rc == 1 and not out.exists() and not chain.exists()
    assert "no posterior sampled (--samples)" in cap.err and "neither the rotation nor the dip is determined" in cap.err
    assert "Traceback" not in cap.err and "posterior (emcee" not in cap.out
    # from Python: NotConverged, and the least-squares calibration is left as it was
    cal = fit_pair(s.accel, s.mag)
    with pytest.raises(NotConverged, match="no posterior sampled"):
        sample_pair(cal, 100)
    assert cal.posterior is None and cal.alignment.method == "none"


# -- real data ------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.skipif(not REAL.exists(), reason=f"real data not present at {REAL}")
def test_real_paired_data_posterior(capsys):
    x = np.loadtxt(REAL, delimiter=",", skiprows=1)[::2]
    cal = fit_pair(x[:, :3], x[:, 3:], static="all", samples=300, seed=1, progress=False)
    al, post = cal.alignment, cal.posterior
    rv, dip = post["rotation_vector_deg"], post["dip_deg"]
    lk = post["likelihood"]
    with capsys.disabled():
        print(f"\nreal data ({len(x)} rows), posterior: dip {dip['mean']:.3f} ± {dip['sd']:.3f} deg "
              f"(Laplace {al.dip_deg:.3f} ± {al.dip_sd_deg:.3f}); rotation vector "
              f"{np.round(rv['mean'], 3)} ± {np.round(rv['sd'], 3)} deg (Laplace "
              f"{np.round(al.rotation_vector_deg, 3)} ± {np.round(al.rotation_sd_deg, 3)}); weights "
              f"accel {lk['accel']['weight']:.3g}, mag {lk['mag']['weight']:.3g}, invariant {lk['invariant']['weight']:.3g}; "
              f"r_hat max {max(np.max(rv['r_hat']), dip['r_hat']):.3f}")
    assert np.all(np.isfinite(rv["sd"])) and np.isfinite(dip["sd"])
    # the hand-held recording's residuals are correlated: the posterior is at least as wide as the i.i.d. Laplace
    assert dip["sd"] >= 0.6 * al.dip_sd_deg
    assert abs(dip["mean"] - al.dip_deg) <= 4 * dip["sd"]


@pytest.mark.slow  # a statistic of a sampled chain: sd ratios at 400 steps (CI runs it: make test-slow)
def test_robust_on_static_poses_is_not_degenerate():
    """A timed session of 14 pauses with --robust: the invariant on averaged poses stays Gaussian (a Student-t
    invariant on 14 poses collapsed: sd 1e-8 deg, invariant sigma 3e-16), and the posterior sds are Laplace-sized.
    Tolerance: sd ratio 0.5-2 (measured 0.82-0.90 at 400 steps; r_hat there is about 1.3, so no tighter)."""
    s = simulate_pair(n=3000, seed=5, pauses=14)
    cal = fit_pair(s.accel, s.mag, s.t)
    assert cal.static["poses"] == 14
    sample_pair(cal, 400, robust=True, seed=2, progress=False)
    al, post = cal.alignment, cal.posterior
    assert post["likelihood"]["kind"] == "student-t" and post["likelihood"]["invariant_kind"] == "gaussian"
    ratio = np.append(np.asarray(post["rotation_perturbation_deg"]["sd"]) / al.rotation_sd_deg,
                      post["dip_deg"]["sd"] / al.dip_sd_deg)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    assert 0.1 < post["invariant_sigma"]["mean"] / al.sigma < 10


def test_a_degenerate_mode_is_refused(session):
    """The guard: a mode whose noise scale fell 1000x below the least-squares one is refused, not sampled."""
    from bayescal.pair.posterior import PairProblem

    cal = fit_pair(session.accel, session.mag)
    prob = PairProblem(cal, None, "gaussian")
    phi = prob.start()
    prob.check_not_degenerate(phi)  # the least-squares point itself is fine
    phi[-1] -= np.log(1000.0)
    with pytest.raises(NotConverged, match="degenerate .*invariant noise below 1/100"):
        prob.check_not_degenerate(phi)
