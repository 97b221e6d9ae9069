"""The calibration file: version 1 files written by bayescal 0.1.0 (golden files under tests/golden)
load, apply and give headings as 0.1.0 did; version 2 round-trips; the layout of version 2 is
pinned; a later version is refused with exit 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import bayescal
from bayescal.calibration import Calibration, PairCalibration, from_json, load
from bayescal.cli.main import main
from bayescal.errors import InputError

GOLDEN = Path(__file__).parent / "golden"
EXPECTED = json.loads((GOLDEN / "v1_expected.json").read_text())
PROBE = np.array(EXPECTED["probe"])
V1 = ("v1_accel", "v1_mag_posterior", "v1_pair")


def _probe(cal):
    return PROBE * cal.field + cal.offset


@pytest.mark.parametrize("name", V1)
def test_v1_golden_file_applies_as_0_1_0_did(name):
    cal = load(GOLDEN / f"{name}.json")
    expected = EXPECTED["expected"][name]
    if name == "v1_pair":
        assert isinstance(cal, PairCalibration)
        raw = np.loadtxt(GOLDEN / "v1_pair_probe.csv", delimiter=",", skiprows=1)
        np.testing.assert_array_equal(cal.mag.apply(_probe(cal.mag)), expected["apply"])
        np.testing.assert_array_equal(cal.heading(raw[:, :3], raw[:, 3:]), expected["heading"])
        np.testing.assert_array_equal(cal.heading(raw[:, :3], raw[:, 3:], declination_deg=0.0),
                                      expected["heading_magnetic"])
        assert cal.declination_deg == pytest.approx(json.loads((GOLDEN / "v1_pair.json").read_text())
                                                    ["reference"]["model"]["declination_deg"])
    else:
        assert isinstance(cal, Calibration)
        np.testing.assert_array_equal(cal.apply(_probe(cal)), expected["apply"])


def test_v1_files_keep_what_they_held():
    mag = load(GOLDEN / "v1_mag_posterior.json")
    raw = json.loads((GOLDEN / "v1_mag_posterior.json").read_text())
    assert mag.posterior["offset"]["mean"] == raw["posterior"]["offset"]["mean"]
    assert mag.significance == raw["significance"] and mag.objective == raw["objective"]
    assert mag.quality["verdict"] == raw["quality"]["verdict"]
    text = mag.summary()  # the posterior table is rendered from the file as it was from the fit
    assert "94% HDI" in text and "significance:" in text
    pair = load(GOLDEN / "v1_pair.json")
    praw = json.loads((GOLDEN / "v1_pair.json").read_text())
    assert pair.accel.sensor == "accel" and pair.mag.sensor == "mag"
    np.testing.assert_array_equal(pair.accel.matrix, praw["accel"]["matrix"])
    np.testing.assert_array_equal(pair.mag.matrix, praw["matrix"])
    assert pair.alignment.method == praw["alignment"]["method"]
    np.testing.assert_allclose(pair.mag_matrix_in_accel_frame, praw["alignment"]["mag_matrix_in_accel_frame"],
                               rtol=1e-12)
    assert pair.static == praw["static"] and pair.reference == praw["reference"]
    assert "alignment magnetometer -> accelerometer" in pair.summary()


@pytest.mark.parametrize("name", V1)
def test_v2_round_trip_is_equal(tmp_path, name):
    cal = load(GOLDEN / f"{name}.json")
    path = cal.save(tmp_path / "cal.json")
    back = load(path)
    assert back == cal and type(back) is type(cal)
    data = json.loads(path.read_text())
    assert data["version"] == 2 and data["kind"] == cal.kind
    assert from_json(json.loads(json.dumps(cal.to_json()))) == cal


def test_equality_is_defined_and_sees_a_change():
    cal = load(GOLDEN / "v1_accel.json")
    other = load(GOLDEN / "v1_accel.json")
    assert cal == other and not (cal != other)
    other.offset = other.offset + 1e-9
    other.matrix = other.misalignment / other.scale[None, :]
    assert cal != other
    assert cal != load(GOLDEN / "v1_pair.json")


def test_v2_layout_snapshot():
    """The keys of version 2, pinned: a change here changes what scripts and firmware workflows read."""
    sensor = load(GOLDEN / "v1_mag_posterior.json").to_json()
    assert list(sensor)[:4] == ["format", "version", "kind", "bayescal_version"]
    assert set(sensor) == {"format", "version", "kind", "bayescal_version", "sensor", "model", "field", "offset",
                           "scale", "misalignment", "matrix", "uncertainty", "quality", "fit", "objective",
                           "posterior", "significance"}
    assert set(sensor["fit"]) == {"converged", "steps", "n", "sigma", "undetermined", "parameters", "theta",
                                  "covariance"}
    assert set(sensor["field"]) == {"magnitude", "unit"}
    pair = load(GOLDEN / "v1_pair.json").to_json()
    assert set(pair) == {"format", "version", "kind", "bayescal_version", "accel", "mag", "alignment", "static",
                         "reference"}
    assert pair["kind"] == "pair" and pair["accel"]["sensor"] == "accel" and pair["mag"]["sensor"] == "mag"
    assert {"rotation", "dip_deg", "dip_sd_deg", "rotation_sd_deg", "method", "mag_matrix_in_accel_frame",
            "mag_matrix_in_accel_frame_sd", "sequential"} <= set(pair["alignment"])
    assert "format" not in pair["accel"] and "version" not in pair["mag"]


def test_a_later_version_is_refused_with_exit_2(tmp_path, capsys):
    data = json.loads((GOLDEN / "v1_accel.json").read_text())
    data["version"] = 3
    path = tmp_path / "future.json"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="version 3 is not supported"):
        bayescal.load(path)
    csv = tmp_path / "r.csv"
    csv.write_text("ax,ay,az\n1,2,3\n")
    assert main(["apply", str(path), str(csv)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "version 3 is not supported" in err and "upgrade bayescal" in err


def test_a_single_sensor_is_not_a_pair():
    with pytest.raises(InputError, match="not one of an accelerometer and magnetometer"):
        PairCalibration.load(GOLDEN / "v1_accel.json")
    with pytest.raises(InputError, match="pair calibration"):
        Calibration.from_json(json.loads((GOLDEN / "v1_pair.json").read_text()))
