"""Accelerometer + magnetometer together: joint fit, alignment, references, heading, CLI."""

import json
from pathlib import Path

import numpy as np
import pytest

from bayescal import model
from bayescal.calibration import Calibration, PairCalibration
from bayescal.cli.main import main
from bayescal.errors import InputError
from bayescal.fitting.ols import paper_ols
from bayescal.pair.align import MAX_DIP_SD_DEG, MAX_SD_DEG, heading, heading_error, rotation_vector
from bayescal.pair.joint import fit_pair
from bayescal.readings.static import select_static
from bayescal.sim.pair import simulate_pair

REAL = Path(__file__).resolve().parents[3] / "shared" / "realdata" / "ckexplorer-accmag" / "acc_mag_log.csv"
N = 1500


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def _png_size(path):
    head = Path(path).read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _held_out(s, seed):
    """Noise-free readings of the same board in 2000 new near-level attitudes (tilt up to 30°).

    Noise free so that the heading error measures the calibration, not the sensor noise
    of single samples (0.5 % noise alone gives about 0.6° per sample at 60° dip).
    """
    return simulate_pair(n=2000, seed=seed, truth=s.truth, orientation="level", tilt_deg=30.0,
                         noise_accel=0.0, noise_mag=0.0)


@pytest.fixture(scope="module")
def sessions():
    out = []
    for seed in (11, 12):
        s = simulate_pair(n=N, seed=seed, rotation_deg=3.0, dip_deg=62.0)
        out.append((s, fit_pair(s.accel, s.mag)))
    return out


def test_rotation_and_dip_recovered_within_4_sd(sessions):
    for s, cal in sessions:
        al = cal.alignment
        assert al.converged and al.determined and al.method == "joint"
        err = np.degrees(rotation_vector(s.truth["rotation"] @ al.rotation.T))
        assert np.all(np.abs(err) <= 4 * al.rotation_sd_deg), (err, al.rotation_sd_deg)
        assert abs(al.dip_deg - 62.0) <= 4 * al.dip_sd_deg, (al.dip_deg, al.dip_sd_deg)
        assert 2.8 < al.angle_deg < 3.2
        # The invariant's spread shrinks from the misalignment to the noise.
        assert al.rms_after < 0.3 * al.rms_before


def test_heading_after_calibration_vs_paper_ols(sessions):
    for k, (s, cal) in enumerate(sessions):
        h = _held_out(s, 500 + k)
        ours = heading_error(cal.heading(h.accel, h.mag), h.truth["heading_deg"])
        # The paper's OLS alone: each sensor centred by its mean, axis-aligned scales, no alignment.
        ba, aa = paper_ols(s.accel)
        bm, am = paper_ols(s.mag)
        paper = heading_error(heading(model.apply(h.accel, ba, aa), model.apply(h.mag, bm, am)), h.truth["heading_deg"])
        assert _rms(ours) <= 0.5, _rms(ours)
        assert _rms(paper) >= 2.0, _rms(paper)  # several degrees (about 4-7° in these sessions)


def test_mag_matrix_in_accel_frame(sessions):
    s, cal = sessions[0]
    a = cal.to_json()["alignment"]
    rm = np.asarray(a["mag_matrix_in_accel_frame"])
    np.testing.assert_allclose(rm, cal.alignment.rotation @ cal.mag.matrix)
    truth = s.truth["rotation"] @ s.truth["mag"]["matrix"]
    sd = np.asarray(a["mag_matrix_in_accel_frame_sd"])
    assert np.all(np.abs(rm - truth) <= 4 * sd + 1e-12)


def test_timed_session_uses_static_poses():
    s = simulate_pair(seed=21, pauses=24, rotation_deg=[2.0, -1.0, 1.5], dip_deg=55.0)
    cal = fit_pair(s.accel, s.mag, s.t)
    st = cal.static
    assert st["mode"] == "time" and st["poses"] == 24 and len(st["intervals"]) == 24
    acc = cal.accel
    assert acc.n == 24 and cal.mag.n == len(s.t)  # accelerometer: one pose per pause; magnetometer: every row
    for (a, b), (c, d) in zip(s.truth["intervals"], st["intervals"]):
        assert a <= c + 5 and d <= b + 5
    al = cal.alignment
    err = np.degrees(rotation_vector(s.truth["rotation"] @ al.rotation.T))
    assert np.all(np.abs(err) <= 4 * al.rotation_sd_deg)
    assert abs(al.dip_deg - 55.0) <= 4 * al.dip_sd_deg
    # With only 6 pauses, --static time cannot fit the accelerometer: a clear error; the default
    # falls back to the calmer half of the rows, and says so.
    few = simulate_pair(seed=22, pauses=6)
    with pytest.raises(InputError, match="distinct static poses"):
        fit_pair(few.accel, few.mag, few.t, static="time")
    cal = fit_pair(few.accel, few.mag, few.t)
    assert cal.static["mode"] == "low-motion" and 0.4 < cal.static["poses"] / len(few.t) < 0.6
    assert "no pauses found" in cal.summary()


def test_location_sets_units_dip_comparison_and_true_north(sessions):
    s, _ = sessions[0]
    cal = fit_pair(s.accel, s.mag, location={"lat": 52.2, "lon": 0.12, "alt_m": 30.0, "date": "2025-06-01"})
    ref = cal.reference
    assert ref["model"]["edition"] == "WMM-2025"
    assert cal.mag.field == pytest.approx(ref["model"]["total_uT"]) and cal.mag.field_unit == "uT"
    acc = cal.accel
    assert acc.field == pytest.approx(9.8126, abs=1e-3) and acc.field_unit == "m/s^2"
    # the simulated dip is 62°, the model's about 67°: the difference and its sd are reported
    al = cal.alignment
    assert ref["dip_minus_model_deg"] == pytest.approx(al.dip_deg - ref["model"]["inclination_deg"])
    assert ref["dip_minus_model_sd_deg"] >= 0.2
    h = _held_out(s, 7)
    dec = ref["model"]["declination_deg"]
    true_h = cal.heading(h.accel, h.mag)
    mag_h = cal.heading(h.accel, h.mag, declination_deg=0.0)
    assert _rms(heading_error(true_h, mag_h + dec)) < 1e-9
    assert _rms(heading_error(true_h, h.truth["heading_deg"] + dec)) <= 0.5


def test_calibration_file_round_trip(tmp_path, sessions):
    s, cal = sessions[0]
    path = cal.save(tmp_path / "pair.json")
    back = Calibration.load(path)
    assert back.kind == "pair" and back == cal and back.mag.sensor == "mag"
    data = json.loads(path.read_text())
    assert data["version"] == 2 and data["kind"] == "pair"
    assert data["accel"]["sensor"] == "accel" and data["mag"]["sensor"] == "mag"
    assert "rotation" in data["alignment"] and "offset" not in data
    h = _held_out(s, 8)
    np.testing.assert_allclose(back.heading(h.accel, h.mag), cal.heading(h.accel, h.mag), atol=1e-9)
    np.testing.assert_allclose(back.accel.matrix, cal.accel.matrix)
    np.testing.assert_allclose(back.alignment.rotation, cal.alignment.rotation)


def test_single_sensor_calibration_has_no_heading(sessions):
    s, _ = sessions[0]
    from bayescal import fit

    cal = fit(s.mag, "mag")
    with pytest.raises(InputError, match="--sensor both"):
        cal.heading(s.accel, s.mag)


# -- command line --------------------------------------------------------------------------------


def test_cli_fit_both_heading_apply(tmp_path, capsys, sessions):
    s, _ = sessions[1]
    csv = s.to_csv(tmp_path / "pair.csv")
    out = tmp_path / "cal.json"
    png = tmp_path / "pair.png"
    rc = main(["fit", str(csv), "--sensor", "both", "--lat", "48.1", "--lon", "11.6", "--alt", "520",
               "--date", "2026-03-01", "--out", str(out), "--plot", str(png)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "alignment magnetometer -> accelerometer" in text and "R·A_m" in text
    # the figure (plots.pair_summary_figure): 15 x 9.5 in at 100 dpi, with content
    assert f"figure written to {png}" in text
    assert _png_size(png) == (1500, 950) and png.stat().st_size > 50_000
    assert "estimated dip - model inclination" in text and "WMM-2025" in text
    cal = Calibration.load(out)
    use = _held_out(s, 9)
    h_csv = use.to_csv(tmp_path / "use.csv")
    assert main(["heading", str(out), str(h_csv)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "heading_true_deg" and len(lines) == 2001
    hh = np.array([float(v) for v in lines[1:]])
    truth = use.truth["heading_deg"] + cal.reference["model"]["declination_deg"]
    assert _rms(heading_error(hh, truth)) <= 0.5
    assert main(["heading", str(out), str(h_csv), "--magnetic"]) == 0
    assert capsys.readouterr().out.startswith("heading_magnetic_deg\n")
    assert main(["apply", str(out), str(h_csv)]) == 0
    applied = capsys.readouterr().out.strip().splitlines()
    assert applied[0] == "ax,ay,az,mx,my,mz" and len(applied) == 2001


def test_cli_static_and_errors(tmp_path, capsys):
    s = simulate_pair(seed=31, pauses=12, rotation_deg=2.0)
    csv = s.to_csv(tmp_path / "timed.csv")
    # single-sensor accelerometer fit from a timed file: static poses only
    assert main(["fit", str(csv), "--sensor", "accel", "--out", str(tmp_path / "a.json")]) == 0
    out = capsys.readouterr().out
    assert "static poses: 12 detected (time)" in out
    assert Calibration.load(tmp_path / "a.json").n == 12
    # --columns is for one sensor
    assert main(["fit", str(csv), "--sensor", "both", "--columns", "0,1,2"]) == 2
    assert "--columns" in capsys.readouterr().err
    # a date outside every model edition
    assert main(["fit", str(csv), "--sensor", "both", "--lat", "1", "--lon", "2", "--date", "2031-01-01"]) == 2
    err = capsys.readouterr().err
    assert "outside every World Magnetic Model edition" in err and "Traceback" not in err
    # --static time without a time column
    plain = simulate_pair(n=200, seed=32).to_csv(tmp_path / "plain.csv")
    assert main(["fit", str(plain), "--sensor", "both", "--static", "time"]) == 2
    assert "needs a time column" in capsys.readouterr().err
    # heading with a single-sensor calibration
    assert main(["heading", str(tmp_path / "a.json"), str(csv)]) == 2
    assert "--sensor both" in capsys.readouterr().err


def test_cli_help_says_metres(capsys):
    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--alt METRES" in text and "in METRES, not km" in text


# -- real data -------------------------------------------------------------------------------------


@pytest.mark.skipif(not REAL.exists(), reason=f"real data not present at {REAL}")
def test_real_paired_data(capsys):
    # CK-Explorer's acc_mag_log.csv: 12000 paired rows, accelerometer already calibrated (g),
    # magnetometer raw (gauss) with a large hard-iron offset; hand-held, mostly moving.
    x = np.loadtxt(REAL, delimiter=",", skiprows=1)[::2]
    cal = fit_pair(x[:, :3], x[:, 3:], static="all")
    al = cal.alignment
    assert al.converged
    assert al.rms_after < al.rms_before
    with capsys.disabled():
        print(f"\nreal data ({len(x)} rows): {al.summary()}")
    assert np.all(np.isfinite(al.rotation_sd_deg)) and al.dip_sd_deg < 0.5


# -- a board kept level: the alignment is flagged, never invented (notebook 05, section 5) ----------


def _honest(al, s):
    """Each rotation axis and the dip: within 4 sd of the truth, or named undetermined with no small sd."""
    err = np.degrees(rotation_vector(s.truth["rotation"] @ al.rotation.T))
    comps = al.undetermined_components
    for k, ax in enumerate("xyz"):
        if f"rotation about {ax}" in comps:
            assert al.rotation_sd_deg[k] > MAX_SD_DEG, (ax, al.rotation_sd_deg)
        else:
            assert abs(err[k]) <= 4 * al.rotation_sd_deg[k], (ax, err, al.rotation_sd_deg, comps)
    if "dip" in comps:
        assert al.dip_sd_deg > MAX_DIP_SD_DEG
    else:
        assert abs(al.dip_deg - s.truth["dip_deg"]) <= 4 * al.dip_sd_deg, (al.dip_deg, al.dip_sd_deg)
    return err


@pytest.fixture(scope="module")
def level_board():
    # Notebook 05's level board: any heading, tilt up to 30°, a 4° rotation, dip 65.6°. Both sensors see only
    # a cap of directions and their fits run off; the invariant alone then gave R 17.5° off and a dip of
    # 80.1° with sds of 0.1-1° and 0.06°.
    s = simulate_pair(n=2000, seed=22, orientation="level", rotation_deg=4.0, dip_deg=65.6)
    return s, fit_pair(s.accel, s.mag)


def test_level_board_alignment_is_flagged_not_invented(level_board):
    s, cal = level_board
    al, acc = cal.alignment, cal.accel
    assert not acc.converged and acc.undetermined  # the cause: the accelerometer calibration ran off
    err = _honest(al, s)
    assert np.max(np.abs(err)) > 5.0 and abs(al.dip_deg - 65.6) > 5.0  # the estimate is wrong here...
    # ...so every component is named, with no sd at all rather than a small one
    assert al.undetermined_components == ["rotation about x", "rotation about y", "rotation about z", "dip"]
    assert np.all(np.isinf(al.rotation_sd_deg)) and np.isinf(al.dip_sd_deg)
    assert not al.rotation_determined and not al.dip_determined
    data = cal.to_json()  # the file: null sds, the components named
    a = data["alignment"]
    assert al.method == a["method"] == "none" and a["undetermined_components"] == al.undetermined_components
    assert data["alignment"]["rotation_sd_deg"] == [None, None, None] and data["alignment"]["dip_sd_deg"] is None
    assert all(v is None for row in data["alignment"]["mag_matrix_in_accel_frame_sd"] for v in row)
    back = PairCalibration.from_json(json.loads(json.dumps(data))).alignment
    assert back.undetermined_components == al.undetermined_components and np.isinf(back.dip_sd_deg)
    # the report
    text = cal.summary().split("alignment (paper §4)")[1]
    assert "(NOT DETERMINED)" in text and "sd unknown unknown unknown" in text and "±" not in text
    assert "rotation about the accelerometer z axis: not determined" in text


def test_cli_names_what_the_level_board_leaves_undetermined(tmp_path, capsys, level_board):
    s, _ = level_board
    csv = s.to_csv(tmp_path / "level.csv")
    png, out = tmp_path / "level.png", tmp_path / "level.json"
    rc = main(["fit", str(csv), "--sensor", "both", "--plot", str(png), "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 1 and not out.exists()  # never a calibration that ran off
    for ax in "xyz":
        assert f"warning: {csv}: alignment: rotation about the accelerometer {ax} axis: not determined" in cap.err
    assert f"warning: {csv}: alignment: dip: not determined" in cap.err
    assert "neither the rotation nor the dip is determined" in cap.err and "Traceback" not in cap.err
    assert "dip 80." in cap.out and "sd unknown" in cap.out
    assert _png_size(png) == (1500, 950)  # the figure is written for a failed fit too (it shows why)


def test_heading_warns_when_the_alignment_is_undetermined(tmp_path, capsys, sessions):
    s, cal = sessions[0]
    data = cal.to_json()
    data["alignment"]["undetermined"] = ["dip (sd 3.0 deg): the data do not pin down the angle"]
    path = tmp_path / "flagged.json"
    path.write_text(json.dumps(data))
    csv = _held_out(s, 10).to_csv(tmp_path / "use.csv")
    assert main(["heading", str(path), str(csv)]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "alignment: dip (sd 3.0 deg)" in err


def test_tilted_enough_board_is_right_within_its_sd():
    # Tilted up to 60°, both calibrations converge; the joint Laplace sd carries their uncertainty.
    s = simulate_pair(n=600, seed=0, orientation="level", tilt_deg=60.0, rotation_deg=4.0, dip_deg=65.6)
    cal = fit_pair(s.accel, s.mag)
    al = cal.alignment
    assert al.method == "joint" and al.determined
    _honest(al, s)


# -- saturated readings, and long sessions -------------------------------------------------------------


def test_rail_readings_are_dropped_before_poses_are_averaged(tmp_path, capsys):
    s = simulate_pair(seed=31, pauses=12, rotation_deg=2.0)
    accel, mag = s.accel.copy(), s.mag.copy()
    (a3, b3), (a7, b7) = s.truth["intervals"][3], s.truth["intervals"][7]
    mid3, mid7 = (a3 + b3) // 2, (a7 + b7) // 2
    accel[mid3:mid3 + 3, 0] = 32767.0  # a knock clips the accelerometer inside pause 3
    mag[mid7:mid7 + 2, 2] = -32768.0  # a magnet saturates the magnetometer inside pause 7
    cal = fit_pair(accel, mag, s.t)
    acc = cal.accel
    assert acc.quality["saturated_rows"] == 3 and cal.mag.quality["saturated_rows"] == 2
    st = cal.static
    assert st["poses"] == 12 and st["saturated_rows_dropped"] == {"accel": 3, "mag": 2}
    bad = np.zeros(len(accel), bool)
    bad[mid3:mid3 + 3] = bad[mid7:mid7 + 2] = True
    poses = cal.fit_rows["accel"]
    for k, (c, d) in enumerate(st["intervals"]):  # rows of the input; each pose averages its clean rows only
        rows = np.arange(c, d)
        np.testing.assert_allclose(poses[k], accel[rows[~bad[rows]]].mean(axis=0), rtol=1e-12)
    assert np.abs(poses).max() < 25_000
    # the same for a single accelerometer from the command line
    csv = simulate_pair(seed=31, pauses=12, rotation_deg=2.0).to_csv(tmp_path / "timed.csv")
    lines = csv.read_text().splitlines()
    row = mid3 + 1  # after the header
    cells = lines[row].split(",")
    cells[1] = "32767.000000"
    lines[row] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    assert main(["fit", str(csv), "--sensor", "accel"]) == 0
    out = capsys.readouterr().out
    assert "static poses: 12 detected (time)" in out and "1 readings at the ADC rails dropped before averaging" in out


def test_static_selection_is_bounded_on_long_sessions():
    """1M rows with a time column and no pause: a clear error, with temporaries well below the input's size."""
    import tracemalloc

    from bayescal.readings.static import sliding_variance

    n = 1_000_000
    rng = np.random.default_rng(0)
    t = np.arange(n) / 100.0
    th, ph = np.pi / 2 + 1.2 * np.sin(0.3 * t), 0.8 * t + 0.5 * np.sin(0.11 * t)  # always turning
    g = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], axis=1)
    raw = np.round(16384.0 * g + 200.0 + rng.normal(0, 50.0, g.shape))
    del th, ph, g
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match="only 0 distinct static poses"):
            select_static(raw, t, "time")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    # one float a row for the variance, one byte for the mask, and blocks of fixed size
    # (the whole-array version took 8.7 times the input here)
    assert peak < 1.5 * raw.nbytes, peak / raw.nbytes
    # block by block gives the same variance as one block, and as the direct sum
    x = raw[:5000]
    v1, full1 = sliding_variance(x, 101, block=777)
    v2, full2 = sliding_variance(x, 101, block=10**7)
    np.testing.assert_allclose(v1, v2, rtol=1e-9)
    assert np.array_equal(full1, full2) and full1[50] and not full1[49] and not full1[-50]
    i = 2500
    assert v1[i] == pytest.approx(x[i - 50:i + 51].var(axis=0, ddof=1).sum(), rel=1e-9)
