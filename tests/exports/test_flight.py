"""ArduPilot and PX4 parameter files, parsed and applied with each firmware's own formula, reproduce ``apply``.

ArduPilot: compass ``field = M (raw + OFS)`` in mG (AP_Compass_Backend::correct_field), accelerometer
``(raw − ACCOFFS) ⊙ ACCSCAL`` in m/s². PX4: magnetometer ``field = S (raw − OFF)`` in gauss
(calibration::Magnetometer::Correct), accelerometer ``(raw − OFF) ⊙ SCALE`` in m/s².
"""

from __future__ import annotations

import numpy as np
import pytest

import bayescal
from bayescal.cli.main import main
from bayescal.sim.sensor import random_truth, simulate

G = 9.80665


def _ardupilot(text) -> dict:
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.split()
            out[name] = float(value)
    return out


def _px4(text) -> dict:
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            vehicle, component, name, value, kind = line.split("\t")
            assert (vehicle, component, kind) == ("1", "1", "9")
            out[name] = float(value)
    return out


def _sym(p, diag, off):
    return np.array([[p[diag[0]], p[off[0]], p[off[1]]], [p[off[0]], p[diag[1]], p[off[2]]],
                     [p[off[1]], p[off[2]], p[diag[2]]]])


def _export(path, capsys, fmt, *extra):
    code = main(["export", str(path), "--format", fmt, *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def mag_ut(tmp_path_factory):
    """A magnetometer in µT (0.15 µT a count), field 50 µT, moderate hard and soft iron."""
    truth = random_truth("mag", np.random.default_rng(4), model="symmetric", soft_iron=0.1)
    truth["offset"] = np.asarray(truth["offset"]) * 0.3
    s = simulate("mag", n=1500, noise=0.01, seed=4, noise_in="raw", truth=truth)
    r = s.readings * 0.15
    cal = bayescal.fit(r, sensor="mag", field=50.0)
    path = tmp_path_factory.mktemp("mag") / "mag.json"
    cal.save(path)
    return path, cal, r


def test_ardupilot_compass_reproduces_apply(mag_ut, capsys):
    path, cal, r = mag_ut
    code, text, err = _export(path, capsys, "ardupilot", "--field-unit", "uT")
    assert code == 0, err
    p = _ardupilot(text)
    m = _sym(p, ["COMPASS_DIA_X", "COMPASS_DIA_Y", "COMPASS_DIA_Z"], ["COMPASS_ODI_X", "COMPASS_ODI_Y", "COMPASS_ODI_Z"])
    ofs = np.array([p["COMPASS_OFS_X"], p["COMPASS_OFS_Y"], p["COMPASS_OFS_Z"]])
    raw_mg = 10 * r[:300]
    field_mg = (raw_mg + ofs) @ m.T
    np.testing.assert_allclose(field_mg, 10 * cal.apply(r[:300]), atol=1e-4 * 500, rtol=0)
    code, text, _ = _export(path, capsys, "ardupilot", "--field-unit", "uT", "--instance", "2")
    assert "COMPASS_OFS2_X" in text and "COMPASS_DIA2_X" in text and "COMPASS_ODI2_Z" in text


def test_px4_magnetometer_reproduces_apply(mag_ut, capsys):
    path, cal, r = mag_ut
    code, text, err = _export(path, capsys, "px4", "--field-unit", "uT")
    assert code == 0, err
    p = _px4(text)
    s = _sym(p, ["CAL_MAG0_XSCALE", "CAL_MAG0_YSCALE", "CAL_MAG0_ZSCALE"],
             ["CAL_MAG0_XODIAG", "CAL_MAG0_YODIAG", "CAL_MAG0_ZODIAG"])
    off = np.array([p["CAL_MAG0_XOFF"], p["CAL_MAG0_YOFF"], p["CAL_MAG0_ZOFF"]])
    field_g = (r[:300] / 100 - off) @ s.T
    np.testing.assert_allclose(field_g, cal.apply(r[:300]) / 100, atol=1e-4 * 0.5, rtol=0)
    assert "CAL_MAG1_XOFF" in _export(path, capsys, "px4", "--field-unit", "uT", "--instance", "1")[1]
    assert "_ID" not in text and "PRIO" not in text and "ROT" not in text


@pytest.mark.parametrize("target", ["ardupilot", "px4"])
def test_accelerometer_reproduces_apply(target, tmp_path, capsys):
    s = simulate("accel", n=1500, noise=0.01, seed=6, noise_in="raw", model="diagonal")
    r = s.readings / 16384.0  # raw in g
    cal = bayescal.fit(r, sensor="accel", model="diagonal")
    cal.save(tmp_path / "acc.json")
    code, text, err = _export(tmp_path / "acc.json", capsys, target)
    assert code == 0, err
    p = _ardupilot(text) if target == "ardupilot" else _px4(text)
    keys = (["INS_ACCOFFS_", "INS_ACCSCAL_"] if target == "ardupilot" else ["CAL_ACC0_", "CAL_ACC0_"])
    if target == "ardupilot":
        off = np.array([p[keys[0] + ax] for ax in "XYZ"])
        scale = np.array([p[keys[1] + ax] for ax in "XYZ"])
    else:
        off = np.array([p[f"CAL_ACC0_{ax}OFF"] for ax in "XYZ"])
        scale = np.array([p[f"CAL_ACC0_{ax}SCALE"] for ax in "XYZ"])
    got = (G * r[:300] - off) * scale
    np.testing.assert_allclose(got, G * cal.apply(r[:300]), atol=1e-4 * G, rtol=0)


def test_dropped_misalignment_is_said_and_warned_when_significant(tmp_path, capsys):
    s = simulate("accel", n=3000, noise=0.005, seed=2, noise_in="raw", model="triangular")
    cal = bayescal.fit(s.readings / 16384.0, sensor="accel")
    cal.save(tmp_path / "acc.json")
    code, text, err = _export(tmp_path / "acc.json", capsys, "ardupilot")
    assert code == 0
    lines = text.splitlines()
    assert sum(line.startswith("# misalignment") and "dropped" in line for line in lines) == 3
    big = [abs(cal.misalignment[i, j]) > 3 * cal.uncertainty["misalignment"][i, j] for i, j in ((1, 0), (2, 0), (2, 1))]
    assert err.count("warning:") == sum(big) == sum(line.startswith("# WARNING: misalignment") for line in lines)
    assert sum(big) >= 1  # the simulated misalignment (1-3 degrees) is many sd at this noise


def test_normalised_and_out_of_range_calibrations_are_refused(mag_ut, tmp_path, capsys):
    s = simulate("mag", n=800, noise=0.01, seed=1)
    bayescal.fit(s.readings, sensor="mag").save(tmp_path / "norm.json")
    for target in ("ardupilot", "px4"):
        code, out, err = _export(tmp_path / "norm.json", capsys, target)
        assert code == 2 and out == "" and "physical units" in err and "--field" in err
        assert len(err.strip().splitlines()) == 1
    path, _, _ = mag_ut
    code, out, err = _export(path, capsys, "ardupilot", "--field-unit", "uT", "--raw-unit", "nT")  # wrong by 1000x
    assert code == 2 and out == "" and "ArduPilot" in err and ("COMPASS_DIA" in err or "COMPASS_OFS" in err)
    code, out, err = _export(path, capsys, "px4", "--field-unit", "uT", "--raw-unit", "nT")
    assert code == 2 and "PX4's scale range 0.1 to 3" in err
    s = simulate("accel", n=800, noise=0.01, seed=1)  # raw counts, exported as if they were g
    bayescal.fit(s.readings, sensor="accel").save(tmp_path / "counts.json")
    code, out, err = _export(tmp_path / "counts.json", capsys, "ardupilot")
    assert code == 2 and out == "" and "INS_ACCSCAL_X" in err and "--raw-unit" in err
    code, out, err = _export(path, capsys, "ardupilot", "--field-unit", "uT", "--instance", "4")
    assert code == 2 and "numbers its sensors 1 to 3" in err
