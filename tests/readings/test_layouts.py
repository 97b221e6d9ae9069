"""Any logger's file fits as it is: every layout below (one file each) gives the calibration the plain
``mx,my,mz`` file gives, to 1e-9 relative; the Raw: layout agrees to its 0.1 µT rounding; the
sensor is recognised without ``--sensor`` and what was assumed is printed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bayescal.cli.main import main
from bayescal.readings.columns import parse_name
from bayescal.sim.sensor import simulate

N = 600


@pytest.fixture(scope="module")
def mag():
    """A magnetometer session in µT (field 48 µT), written with 6 decimals as every layout writes it."""
    s = simulate("mag", n=N, noise=0.01, seed=11, field=48.0)
    return np.round(s.readings, 6)


def _rows(m, fmt="{:.6f}", sep=",", end="\n", lead=None, trail=""):
    out = []
    for i, row in enumerate(m):
        cells = ([lead(i)] if lead else []) + [fmt.format(v) for v in row]
        out.append(sep.join(cells) + trail + end)
    return "".join(out)


LAYOUTS = {
    "Time,MagX,MagY,MagZ": lambda m: "Time,MagX,MagY,MagZ\n" + _rows(m, lead=lambda i: f"{0.01 * i:.2f}"),
    "9 columns AccX..MagZ": lambda m: "AccX,AccY,AccZ,GyroX,GyroY,GyroZ,MagX,MagY,MagZ\n"
                                      + _rows(m, lead=lambda i: "0.01,0.02,1.0,0.1,0.2,0.3"),
    "mag_x,mag_y,mag_z": lambda m: "mag_x,mag_y,mag_z\n" + _rows(m),
    "Mag X, mag.y, magZ": lambda m: "Mag X,mag.y,magZ\n" + _rows(m),
    "Bx,By,Bz": lambda m: "Bx,By,Bz\n" + _rows(m),
    "units in names [uT]": lambda m: "mag_x [uT],mag_y [uT],mag_z [uT]\n" + _rows(m),
    "units in names _uT": lambda m: "mag_x_uT,mag_y_uT,mag_z_uT\n" + _rows(m),
    "quoted header": lambda m: '"mx","my","mz"\n' + _rows(m),
    "trailing delimiter": lambda m: "mx,my,mz,\n" + _rows(m, trail=","),
    "units row": lambda m: "mx,my,mz\nuT,uT,uT\n" + _rows(m),
    "semicolons and decimal commas": lambda m: "mx;my;mz\n" + _rows(m, sep=";").replace(".", ","),
    "BOM and CRLF": lambda m: "\ufeffmx,my,mz\r\n" + _rows(m, end="\r\n"),
    "CR line endings": lambda m: "mx,my,mz\r" + _rows(m, end="\r"),
    "tabs, headerless": lambda m: _rows(m, sep="\t"),
    "ArduPilot TimeUS": lambda m: "TimeUS,MagX,MagY,MagZ\n" + _rows(m, lead=lambda i: str(1_000_000 + 10_000 * i)),
    "ArduPilot MAG message": lambda m: "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ\n"
                                       + _rows(m, lead=lambda i: f"{1_000_000 + 10_000 * i},0", trail=",1,2,3"),
    "phyphox export": lambda m: '"Time (s)","Magnetic Field x (µT)","Magnetic Field y (µT)","Magnetic Field z (µT)",'
                                '"Absolute field (µT)"\n'
                                + "".join(f"{0.01 * i:.2f},{a:.6f},{b:.6f},{c:.6f},{np.sqrt(a*a+b*b+c*c):.6f}\n"
                                          for i, (a, b, c) in enumerate(m)),
    "Sensor Logger (ns time, z,y,x)": lambda m: "time,seconds_elapsed,z,y,x\n"
                                                + "".join(f"{1_700_000_000_000_000_000 + 10_000_000 * i},{0.01 * i:.2f},"
                                                          f"{c:.6f},{b:.6f},{a:.6f}\n" for i, (a, b, c) in enumerate(m)),
}


def _fit(path, capsys, *extra):
    rc = main(["fit", str(path), "--json", *extra])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    return json.loads(cap.out), cap.err


@pytest.fixture(scope="module")
def plain(mag, tmp_path_factory):
    path = tmp_path_factory.mktemp("plain") / "plain.csv"
    path.write_text("mx,my,mz\n" + _rows(mag))
    return path


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_layout_fits_as_the_plain_file_does(name, mag, plain, tmp_path, capsys):
    want, err = _fit(plain, capsys)
    assert "calibrating the magnetometer" in err
    path = tmp_path / "layout.csv"
    path.write_bytes(LAYOUTS[name](mag).encode("utf-8"))
    got, err = _fit(path, capsys)
    assert got["sensor"] == "mag", err  # recognised without --sensor
    assert "note:" in err and ("magnetometer" in err)  # what was assumed, said
    for key in ("offset", "matrix"):
        a, b = np.asarray(got[key]), np.asarray(want[key])
        assert np.max(np.abs(a - b)) <= 1e-9 * np.max(np.abs(b)), (name, key)


def test_a_headerless_file_says_which_sensor_it_assumed(mag, tmp_path, capsys):
    path = tmp_path / "headerless.txt"
    path.write_text(_rows(mag, sep="\t"))
    got, err = _fit(path, capsys)
    assert got["sensor"] == "mag"
    assert "read as the magnetometer" in err and "pass --sensor accel" in err
    acc = tmp_path / "accel.txt"
    s = simulate("accel", n=N, noise=0.01, seed=3)
    acc.write_text(_rows(s.readings, sep=" "))
    got, err = _fit(acc, capsys)
    assert got["sensor"] == "accel" and "read as the accelerometer" in err


def test_an_ambiguous_headerless_file_asks_for_the_sensor(mag, tmp_path, capsys):
    path = tmp_path / "odd.txt"
    path.write_text(_rows(mag * 3.0, sep=" "))  # a sphere of 144: neither 1 g nor a field in µT
    assert main(["fit", str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "pass --sensor accel or --sensor mag" in err
    assert main(["fit", str(path), "--sensor", "mag", "--json"]) == 0


def test_raw_lines_agree_to_their_rounding_and_the_other_lines_are_counted(mag, plain, tmp_path, capsys):
    counts = np.rint(mag * 10).astype(int)  # Raw: magnetometer counts are 0.1 µT
    lines = []
    for i, (x, y, z) in enumerate(counts):
        lines.append(f"Raw:0,0,8192,0,0,0,{x},{y},{z}")
        if i % 50 == 0:
            lines += ["Uni:0.00,0.00,9.80,0.0000,0.0000,0.0000,1.0,2.0,3.0", "Cal1:0,0,0,0,0,0,0,0,0,48.0"]
    raw = tmp_path / "motioncal.log"
    raw.write_text("\n".join(lines) + "\n")
    got, err = _fit(raw, capsys, "--sensor", "mag")
    assert "lines that are not readings" in err and f"{2 * len(range(0, N, 50))} lines" in err
    rounded = tmp_path / "rounded.csv"
    rounded.write_text("mx,my,mz\n" + _rows(counts / 10.0))
    want, _ = _fit(rounded, capsys)
    for key in ("offset", "matrix"):
        np.testing.assert_allclose(got[key], want[key], rtol=1e-9, atol=1e-12)
    exact, _ = _fit(plain, capsys)
    assert np.max(np.abs(np.asarray(got["offset"]) - exact["offset"])) < 0.05  # µT: within the 0.1 µT steps


def test_the_pair_columns_are_calibrated_together_without_flags(tmp_path, capsys):
    from bayescal.sim.pair import simulate_pair

    csv = simulate_pair(seed=31, pauses=12, rotation_deg=2.0).to_csv(tmp_path / "pair.csv")
    assert main(["fit", str(csv)]) == 0
    cap = capsys.readouterr()
    assert "calibrating both together" in cap.err and "alignment magnetometer -> accelerometer" in cap.out


@pytest.mark.parametrize("text, name, unit", [
    ("MagX", "mx", None), ("mag_x", "mx", None), ("mag.x", "mx", None), ("Mag X", "mx", None), ("magX", "mx", None),
    ("Bz", "mz", None), ("hy", "my", None), ("m_x", "mx", None),
    ("AccX", "ax", None), ("acc_x", "ax", None), ("accel.y", "ay", None), ("a_z", "az", None), ("ax (g)", "ax", "g"),
    ("GyroZ", "gz", None), ("gyr_x", "gx", None), ("gy", "gy", None),
    ("x", "x", None), ("X_gauss", "x", "G"),
    ("mag_x [uT]", "mx", "uT"), ("mag_x(uT)", "mx", "uT"), ("mag_x_uT", "mx", "uT"), ("MagX_mgauss", "mx", "mG"),
    ("acc_x_ms2", "ax", "m/s^2"),
    ("t", "t", None), ("time", "t", None), ("Time", "t", None), ("timestamp", "t", None), ("t_host", "t", "s"),
    ("TimeUS", "t", "us"), ("millis", "t", "ms"), ("time_ms", "t", "ms"),
    ("temp", "temp", None), ("temp_c", "temp", "C"), ("temperature", "temp", None), ("T", "temp", None),
    ('"mx"', "mx", None), ("Fs", "fs", None),
])
def test_the_column_vocabulary(text, name, unit):
    col = parse_name(text)
    assert (col.name, col.unit) == (name, unit)


def test_a_file_whose_columns_cannot_be_placed_lists_them(tmp_path, capsys):
    path = tmp_path / "odd.csv"
    path.write_text("Speed,Heading,Depth\n" + "1,2,3\n" * 20)
    assert main(["fit", str(path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Speed, Heading, Depth" in err
