"""Every bad input gets a clear error; no calibration file is ever wrong or half-written.

Each row of the table in docs/errors.md is a test here, through ``main([...])``:
the exit code, and the one line on stderr naming the file, the line where it
applies, what is wrong and what to do.
"""

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import bayescal
from bayescal.calibration import Calibration
from bayescal.cli.main import main
from bayescal.errors import InputError
from bayescal.readings.formats import iter_readings, read_readings
from bayescal.sim.sensor import simulate

N = 300  # one size for every session fitted here, so the jitted solve compiles once


def run(argv, capsys):
    """``(exit code, stdout, stderr)`` of ``main(argv)`` (argparse usage errors exit through SystemExit)."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(err, code, expected_code, *parts, path=None, line=None, command="fit"):
    """The contract of every failure: the code, one line, the command, the file, the line, the hint."""
    assert code == expected_code, err
    err = err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    assert err.startswith(f"bayescal {command}: error: "), err
    if path is not None:
        where = f"{path}:{line}: " if line is not None else f"{path}: "
        assert where in err, (where, err)
    assert "; " in err.split(": error: ", 1)[1], f"no advice in {err!r}"
    for part in parts:
        assert part in err, (part, err)


def strict_json(path):
    """Parse a written file refusing NaN and Infinity, which are not JSON."""
    def refuse(name):
        raise AssertionError(f"{name} in {path}")
    return json.loads(Path(path).read_text(), parse_constant=refuse)


def csv_text(readings, header="ax,ay,az"):
    return header + "\n" + "".join(f"{x:.6f},{y:.6f},{z:.6f}\n" for x, y, z in readings)


@pytest.fixture(scope="module")
def session():
    return simulate("accel", n=N, noise=0.005, seed=8)


@pytest.fixture(scope="module")
def good(tmp_path_factory, session):
    p = tmp_path_factory.mktemp("good") / "good.csv"
    p.write_text(csv_text(session.readings))
    return p


@pytest.fixture(scope="module")
def good_cal(tmp_path_factory, good):
    p = tmp_path_factory.mktemp("cal") / "cal.json"
    assert main(["fit", str(good), "--out", str(p)]) == 0
    return p


def with_row(session, row, at=3):
    """The good session's text with one row replaced by ``row`` (text), at file line ``at``."""
    lines = csv_text(session.readings).splitlines()
    lines[at - 1] = row
    return "\n".join(lines) + "\n"


# -- rows of the table that are errors in the readings file ---------------------------------------------------------

BAD_FILES = [
    # id, content (str or bytes, or a function of the session), expected line, what the message says
    ("empty file", "", None, ["the file is empty", "record a session"]),
    ("only comments", "# nothing yet\n\n", None, ["the file is empty"]),
    ("header only", "ax,ay,az\n", 1, ["no numeric rows after the header", "header only"]),
    ("text, no numbers", "hello\nworld\nthis is not data\n", None, ["no numeric rows in 3 lines of text"]),
    ("non-numeric cell", lambda s: with_row(s, "1.0,abc,3.0", at=5), 5,
     ["not a number in column ay: 'abc'", "--skip-bad-rows"]),
    ("NaN", lambda s: with_row(s, "1.0,nan,3.0", at=7), 7, ["NaN or infinite value in column ay"]),
    ("inf", lambda s: with_row(s, "1.0,2.0,-inf", at=4), 4, ["NaN or infinite value in column az"]),
    ("overflow to inf", lambda s: with_row(s, "1e400,2.0,3.0", at=9), 9, ["too large for floating point"]),
    ("huge value", lambda s: with_row(s, "5e299,2.0,3.0", at=2), 2, ["beyond any sensor's range", "column ax"]),
    ("too few fields", lambda s: with_row(s, "1.0,2.0", at=6), 6, ["expected 3 fields, found 2"]),
    ("too many fields", lambda s: with_row(s, "1.0,2.0,3.0,4.0", at=6), 6, ["expected 3 fields, found 4"]),
    ("mixed delimiters", lambda s: with_row(s, "1.0;2.0;3.0", at=8), 8,
     ["expected 3 fields, found 1 (mixed delimiters?)"]),
    ("tab among commas", lambda s: with_row(s, "1.0\t2.0,3.0", at=8), 8, ["(mixed delimiters?)"]),
    ("header and rows differ", "ax;ay;az\n1,2,3\n", 2, ["different delimiters"]),
    ("header width", "ax,ay,az,t\n1,2,3\n", 2, ["the header has 4 columns but the first row has 3"]),
    ("no xyz columns", "a,b,c\n1,2,3\n", 1, ["no x,y,z columns", "--columns"]),
    ("headerless, 5 columns", "1 2 3 4 5\n6 7 8 9 10\n", 1, ["5 numeric columns and no header", "--columns"]),
    ("binary garbage", bytes(range(256)) * 8, None, ["binary data", "CSV text"]),
    ("binary, no NUL", bytes(np.random.default_rng(0).integers(1, 256, 4000, dtype=np.uint8)), None, ["binary data"]),
    ("UTF-16", "ax,ay,az\n1,2,3\n".encode("utf-16"), None, ["UTF-16", "UTF-8"]),
    ("not UTF-8", "ax,ay,az\n1,2,3\n# caf\xe9\n4,5,6\n".encode("latin-1"), 3, ["not UTF-8 text", "save the file as UTF-8"]),
    ("one endless line", b"1," * 3_000_000, 1, ["without a line break"]),
    ("Raw: line short", "Raw:1,2,3\n", 1, ["a Raw: line needs 9 integers, found 3"]),
    ("Raw: none", "Uni:1,2,3\nRaw:\n", 2, ["a Raw: line needs 9 integers"]),
]


@pytest.mark.parametrize("name,content,line,parts", BAD_FILES, ids=[b[0] for b in BAD_FILES])
def test_bad_readings_file(name, content, line, parts, session, tmp_path, capsys):
    p = tmp_path / "session.csv"
    content = content(session) if callable(content) else content
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    code, out, err = run(["fit", p], capsys)
    assert_one_line_error(err, code, 2, *parts, path=p, line=line)
    with pytest.raises(InputError):  # the same error from the Python reader
        read_readings(p)


def test_bad_row_is_skipped_and_counted_with_skip_bad_rows(session, tmp_path, capsys):
    p = tmp_path / "one_bad.csv"
    lines = csv_text(session.readings).splitlines()
    p.write_text("\n".join(lines[:4] + ["1.0,abc,3.0"] + lines[4:]) + "\n")
    out = tmp_path / "cal.json"
    code, stdout, err = run(["fit", p, "--skip-bad-rows", "--out", out], capsys)
    assert code == 0, err
    assert "(1 bad rows skipped)" in stdout
    cal = strict_json(out)
    assert cal["quality"]["skipped_rows"] == 1 and cal["fit"]["n"] == N


# -- rows of the table about the data rather than its text ----------------------------------------------------------

def test_stuck_sensor(tmp_path, capsys):
    p = tmp_path / "stuck.csv"
    p.write_text("ax,ay,az\n" + "120,-40,16390\n" * 50)
    code, _, err = run(["fit", p], capsys)
    assert_one_line_error(err, code, 1, "the sensor is stuck", "check the wiring", path=p)


def test_stuck_sensor_flickering_by_one_count(tmp_path, capsys):
    p = tmp_path / "flicker.csv"
    p.write_text("ax,ay,az\n" + "120,-40,16390\n121,-40,16390\n120,-41,16390\n" * 40)
    code, _, err = run(["fit", p], capsys)
    assert_one_line_error(err, code, 1, "only 3 distinct readings among 120 rows", path=p)


def test_fewer_than_10_rows(session, tmp_path, capsys):
    p = tmp_path / "short.csv"
    p.write_text(csv_text(session.readings[:7]))
    code, _, err = run(["fit", p], capsys)
    assert_one_line_error(err, code, 2, "only 7 usable readings; at least 10 are needed", path=p)


def test_planar_and_single_axis_rotation(tmp_path, capsys):
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    circle = tmp_path / "about_z.csv"  # turned about z only: the readings lie on a plane
    circle.write_text(csv_text(np.c_[16384 * np.cos(t), 16384 * np.sin(t), np.full_like(t, 300.0)]))
    code, _, err = run(["fit", circle], capsys)
    assert_one_line_error(err, code, 2, "lie on a plane", "rotate the sensor about a second axis", path=circle)
    line = tmp_path / "one_axis.csv"  # flipped along one axis
    line.write_text(csv_text(np.c_[np.zeros_like(t), np.zeros_like(t), 16384 * np.cos(t)]))
    code, _, err = run(["fit", line], capsys)
    assert_one_line_error(err, code, 2, "lie on a line", path=line)


def test_perfect_sphere_is_a_valid_result(tmp_path, capsys):
    """Readings already on the unit sphere: nothing to correct, and that is a valid calibration."""
    u = np.random.default_rng(5).normal(size=(N, 3))
    p = tmp_path / "sphere.csv"
    p.write_text(csv_text(u / np.linalg.norm(u, axis=1, keepdims=True), "x,y,z"))
    out = tmp_path / "cal.json"
    code, stdout, err = run(["fit", p, "--out", out], capsys)
    assert code == 0, err
    cal = strict_json(out)  # exact zeros and tiny standard errors: still finite, still JSON
    np.testing.assert_allclose(cal["offset"], 0, atol=1e-6)
    np.testing.assert_allclose(cal["matrix"], np.eye(3), atol=1e-6)
    assert cal["quality"]["residual_percent"] < 1e-3 and cal["fit"]["converged"]  # 6-decimal rounding in the file
    assert "converged: yes" in stdout


def test_duplicate_rows_are_counted_and_warned(session, tmp_path, capsys):
    p = tmp_path / "twice.csv"  # a logger that wrote every sample twice
    p.write_text(csv_text(np.repeat(session.readings[: N // 2], 2, axis=0)))
    out = tmp_path / "cal.json"
    code, _, err = run(["fit", p, "--out", out], capsys)
    assert code == 0
    assert f"warning: {p}: 150 of 300 readings repeat an earlier reading exactly" in err
    assert strict_json(out)["quality"]["duplicate_rows"] == 150
    few = tmp_path / "few_distinct.csv"
    few.write_text(csv_text(np.tile(session.readings[:6], (20, 1))))
    code, _, err = run(["fit", few], capsys)
    assert_one_line_error(err, code, 1, "only 6 distinct readings among 120 rows", path=few)


def test_saturated_readings_are_dropped_and_counted(session, tmp_path, capsys):
    raw = np.round(session.readings)
    rails = raw.copy()
    rails[:12, 0], rails[12:20, 2], rails[20:25, 1] = 32767, -32768, -32767  # clipped at the ADC's rails
    p = tmp_path / "rails.csv"
    p.write_text(csv_text(rails))
    out = tmp_path / "cal.json"
    code, stdout, err = run(["fit", p, "--out", out], capsys)
    assert code == 0, err
    assert f"warning: {p}: 25 readings at the ADC rails (+32767/-32768) dropped, the first at line 2" in err
    assert "note: 25 readings at the ADC rails" in stdout
    cal = strict_json(out)
    assert cal["quality"]["saturated_rows"] == 25 and cal["fit"]["n"] == N - 25
    clean = bayescal.fit(raw[25:], sensor="accel")  # the same as fitting without those rows
    np.testing.assert_allclose(cal["offset"], clean.offset, rtol=1e-7, atol=1e-6)
    from bayescal.errors import CannotCalibrate

    with pytest.raises(CannotCalibrate, match="no ellipsoid"):  # kept, they wreck the cloud: no calibration
        bayescal.fit(rails, sensor="accel", rails=None)


def test_all_saturated_is_an_error(tmp_path, capsys):
    p = tmp_path / "clipped.csv"
    p.write_text("ax,ay,az\n" + "32767,32767,-32768\n-32768,32767,32767\n" * 10)
    code, _, err = run(["fit", p], capsys)
    assert_one_line_error(err, code, 2, "only 0 usable readings (20 at the ADC rails were dropped)",
                          "within the sensor's range", path=p)


def test_saturation_in_motioncal_raw_lines(session, tmp_path):
    """Raw: lines are counts scaled to g: the rails are found in the scaled values too."""
    counts = np.round(session.readings / 2).astype(int)  # about 8192 counts per g, as MotionCal's accel
    counts[:4, 1] = 32767
    text = "".join(f"Raw:{a},{b},{c},0,0,0,{a // 10},{b // 10},{c // 10 + 1}\n" for a, b, c in counts)
    p = tmp_path / "raw.txt"
    p.write_text(text)
    r = read_readings(p)
    cal = bayescal.fit(r.data("accel"), sensor="accel", rails=r.rails("accel"), lines=r.lines)
    assert cal.quality["saturated_rows"] == 4 and cal.quality["saturated_first_line"] == 1


def test_huge_values_through_the_python_api(session):
    with pytest.raises(InputError, match=r"beyond any sensor's range"):
        bayescal.fit(session.readings * 1e300, sensor="accel")
    with pytest.raises(InputError, match="NaN or infinite"):
        bayescal.fit(np.vstack([session.readings, [np.nan, 0, 0]]), sensor="accel")


# -- ten million rows ---------------------------------------------------------------------------------------------

def test_row_limit_refuses_with_the_line(session, tmp_path, capsys, monkeypatch):
    """The reader refuses more than MAX_ROWS (20 million; BAYESCAL_MAX_ROWS here) rows, naming the first line beyond."""
    p = tmp_path / "long.csv"
    p.write_text(csv_text(session.readings))
    monkeypatch.setenv("BAYESCAL_MAX_ROWS", "250")
    code, _, err = run(["fit", p], capsys)
    assert_one_line_error(err, code, 2, "more than 250 readings", "BAYESCAL_MAX_ROWS", path=p, line=252)
    monkeypatch.setenv("BAYESCAL_MAX_ROWS", "lots")
    code, _, err = run(["fit", p], capsys)
    assert code == 2 and "BAYESCAL_MAX_ROWS='lots' is not a positive whole number" in err


def test_long_sessions_are_thinned_for_the_fit(session):
    r = np.vstack([session.readings] * 4)  # 1200 rows, the fit keeps every 4th
    cal = bayescal.fit(r, sensor="accel", max_rows=300)
    assert cal.n == 300 and cal.quality["thinned"] == {"rows": 1200, "every": 4}
    assert "1,200 readings thinned to every 4th" in cal.summary()
    np.testing.assert_array_equal(cal.offset, bayescal.fit(r[::4], sensor="accel", max_rows=None).offset)


def test_reading_in_blocks_gives_the_same_rows(session, tmp_path):
    """Block boundaries (here every ~1 kB) change neither what is read nor the line numbers."""
    lines = ["t,ax,ay,az"] + [f"{i},{x:.6f},{y:.6f},{z:.6f}" for i, (x, y, z) in enumerate(session.readings)]
    lines[40:40] = ["# a comment", "", "  "]  # file lines 41-43
    lines[200] = "1.0,abc,3.0,4.0"  # file line 201, in a later block
    p = tmp_path / "blocks.csv"
    p.write_text("\n".join(lines) + "\n")
    whole = read_readings(p, skip_bad_rows=True)
    parts = list(iter_readings(p, skip_bad_rows=True, block_bytes=1000))
    assert len(parts) > 10
    np.testing.assert_array_equal(np.vstack([q.data("accel") for q in parts]), whole.data("accel"))
    np.testing.assert_array_equal(np.concatenate([q.lines for q in parts]), whole.lines)
    np.testing.assert_array_equal(np.concatenate([q.time for q in parts]), whole.time)
    assert whole.skipped_lines == [201] and whole.n == N - 1
    assert not {41, 42, 43} & set(whole.lines) and whole.lines[0] == 2 and whole.lines[-1] == len(lines)
    with pytest.raises(InputError, match=r":201: not a number in column ax: 'abc'"):
        list(iter_readings(p, block_bytes=1000))


@pytest.fixture(scope="module")
def million(tmp_path_factory):
    """A million-row session (38 MB): 1000 rows repeated, with a time column."""
    s = simulate("accel", n=1000, noise=0.005, seed=2)
    block = "".join(f"{i * 1e-3:.3f},{x:.3f},{y:.3f},{z:.3f}\n" for i, (x, y, z) in enumerate(s.readings))
    p = tmp_path_factory.mktemp("big") / "million.csv"
    with open(p, "w") as f:
        f.write("t,ax,ay,az\n")
        for _ in range(1000):
            f.write(block)
    return p


def _peak_rss_mb(code: str) -> float:
    """Peak resident memory of a fresh interpreter running ``code``, in MB, over its start-up."""
    prog = ("import resource, numpy, bayescal.readings.formats, bayescal.cli.main\n"
            "base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            f"{code}\n"
            "print((resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024)")
    res = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    return float(res.stdout.strip().splitlines()[-1])


def test_reader_memory_is_the_readings_not_the_text(million):
    """1 M rows: the arrays take 40 MB (3 + 1 columns and a line number, 8 bytes each); reading the text whole
    (the reader before it streamed blocks) took 4-5 times the file's 38 MB on top."""
    grown = _peak_rss_mb(f"r = bayescal.readings.formats.read_readings({str(million)!r}); assert r.n == 1_000_000")
    assert grown < 70, f"reading 1 M rows grew the process by {grown:.0f} MB"


def test_apply_streams_in_bounded_memory(million, good_cal, tmp_path):
    out = tmp_path / "calibrated.csv"
    grown = _peak_rss_mb(f"assert bayescal.cli.main.main(['apply', {str(good_cal)!r}, {str(million)!r}, "
                         f"'--out', {str(out)!r}]) == 0")
    assert grown < 40, f"apply on 1 M rows grew the process by {grown:.0f} MB"
    with open(out) as f:
        assert f.readline() == "ax,ay,az\n"
        first = np.array(f.readline().split(","), dtype=float)
    r = read_readings(million)
    np.testing.assert_allclose(first, Calibration.load(good_cal).apply(r.data("accel")[0]), rtol=1e-8)
    assert sum(1 for _ in open(out)) == 1_000_001


# -- options -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("argv,parts,line", [
    (["--columns", "0,1"], ["--columns needs three columns"], None),
    (["--columns", "0,1,7"], ["the file has only 3 columns (0 to 2)", "count columns from 0"], 2),
    (["--columns", "ax,ay,qq"], ["no column named qq (found ax, ay, az)"], 2),
    (["--columns", "0,0,1"], ["names a column twice"], None),
    (["--columns=-1,0,1"], ["indices count from 0"], None),
    (["--sensor", "gyro"], ["unknown --sensor 'gyro'", "choose one of accel, mag"], None),
    (["--model", "cubic"], ["unknown --model 'cubic'", "triangular"], None),
    (["--field", "-1"], ["field must be a positive number"], None),
    (["--field", "nan"], ["field must be a positive number"], None),
])
def test_bad_options(argv, parts, line, good, capsys):
    code, _, err = run(["fit", good, *argv], capsys)
    assert_one_line_error(err, code, 2, *parts)
    if line is not None or "--columns" in argv:
        assert f"{good}:" in err  # a --columns problem names the file


def test_usage_errors_are_one_line(capsys, good):
    code, _, err = run(["fit", good, "--field", "abc"], capsys)
    assert_one_line_error(err, code, 2, "argument --field: invalid float value: 'abc'", "see 'bayescal fit --help'")
    code, _, err = run(["fit"], capsys)
    assert_one_line_error(err, code, 2, "the following arguments are required: file")


def test_simulate_options(tmp_path, capsys):
    out = tmp_path / "s.csv"
    code, _, err = run(["simulate", "--model", "cubic", "--out", out], capsys)
    assert_one_line_error(err, code, 2, "unknown --model 'cubic'", command="simulate")
    code, _, err = run(["simulate", "--noise", "-0.1", "--out", out], capsys)
    assert_one_line_error(err, code, 2, "--noise", command="simulate")
    code, _, err = run(["simulate", "--n", "0", "--out", out], capsys)
    assert_one_line_error(err, code, 2, "--n must be", command="simulate")
    assert not out.exists()


# -- calibration files ---------------------------------------------------------------------------------------------

def _edited(cal_path, edit):
    data = json.loads(Path(cal_path).read_text())
    edit(data)
    return data


def _set(key, value):
    def edit(d):
        d[key] = value
    return edit


def _set_fit(key, value):
    def edit(d):
        d["fit"][key] = value
    return edit


BAD_CALIBRATIONS = [
    ("future version", _set("version", 99), ["calibration format version 99 is not supported", "reads versions 1, 2",
                                             "upgrade bayescal"]),
    ("unknown old version", _set("version", 0), ["calibration format version 0 is not supported", "refit"]),
    ("no version", lambda d: d.pop("version"), ["version None is not supported"]),
    ("not a calibration", lambda d: d.clear() or d.update({"a": 1}), ["not a bayescal calibration file"]),
    ("offset shape", _set("offset", [1.0, 2.0]), ["offset has shape (2,), expected (3,)", "damaged"]),
    ("matrix shape", _set("matrix", [[1.0, 0.0], [0.0, 1.0]]), ["matrix has shape (2, 2), expected (3, 3)"]),
    ("ragged matrix", _set("matrix", [[1.0, 0.0, 0.0], [0.0, 1.0], [0.0]]), ["matrix is not numeric"]),
    ("text offset", _set("offset", "zero"), ["offset is not numeric"]),
    ("null offset", _set("offset", [0.0, None, 0.0]), ["offset holds a NaN or infinite value"]),
    ("missing scale", lambda d: d.pop("scale"), ["missing scale"]),
    ("edited matrix", lambda d: d["matrix"][0].__setitem__(0, 2 * d["matrix"][0][0]), ["matrix does not agree"]),
    ("unknown model", _set("model", "cubic"), ["unknown model 'cubic'"]),
    ("unknown sensor", _set("sensor", "gyro"), ["unknown sensor 'gyro'"]),
    ("field", _set("field", {"magnitude": -1}), ["field.magnitude must be a positive number"]),
    ("quality list", _set("quality", [1, 2]), ["quality must be an object, not list"]),
    ("fit text", _set("fit", "done"), ["fit must be an object, not str"]),
    ("steps", _set_fit("steps", "many"), ["fit.steps must be a whole number"]),
    ("theta shape", _set_fit("theta", [1.0, 2.0]), ["fit.theta has shape (2,), expected (9,)"]),
    ("covariance shape", _set_fit("covariance", [[1.0]]), ["fit.covariance has shape (1, 1), expected (9, 9)"]),
    ("uncertainty list", _set("uncertainty", [0.1]), ["uncertainty must be an object"]),
]


@pytest.mark.parametrize("name,edit,parts", BAD_CALIBRATIONS, ids=[b[0] for b in BAD_CALIBRATIONS])
def test_bad_calibration_file(name, edit, parts, good_cal, good, tmp_path, capsys):
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(_edited(good_cal, edit)))
    out = tmp_path / "out.csv"
    code, stdout, err = run(["apply", p, good, "--out", out], capsys)
    assert_one_line_error(err, code, 2, *parts, path=p, command="apply")
    assert not out.exists() and stdout == ""


@pytest.mark.parametrize("content,parts,line", [
    ("[1, 2]", ["not a bayescal calibration file"], None),
    ('{"format": "bayescal.calibration",\n "version": 1,\n oops}', ["not valid JSON"], 3),
    ("[" * 100_000, ["not valid JSON"], None),
    (b"\x89PNG\r\n\x1a\n\xff\xfe", ["not UTF-8 text"], None),
])
def test_calibration_that_is_not_json(content, parts, line, good, tmp_path, capsys):
    p = tmp_path / "cal.json"
    (p.write_bytes if isinstance(content, bytes) else p.write_text)(content)
    code, _, err = run(["apply", p, good], capsys)
    assert_one_line_error(err, code, 2, *parts, path=p, line=line, command="apply")


def test_missing_calibration_file(good, tmp_path, capsys):
    code, _, err = run(["apply", tmp_path / "nope.json", good], capsys)
    assert_one_line_error(err, code, 2, "no such file", path=tmp_path / "nope.json", command="apply")


def test_calibration_round_trip_is_exact(good_cal):
    cal = Calibration.load(good_cal)
    again = Calibration.from_json(json.loads(json.dumps(cal.to_json())))
    for key in ("offset", "scale", "misalignment", "matrix", "theta", "cov"):
        np.testing.assert_array_equal(getattr(again, key), getattr(cal, key))


# -- output paths --------------------------------------------------------------------------------------------------

def test_output_in_a_missing_folder_fails_before_the_fit(good, tmp_path, capsys):
    out = tmp_path / "no" / "such" / "cal.json"
    t0 = time.perf_counter()
    code, stdout, err = run(["fit", good, "--out", out], capsys)
    assert_one_line_error(err, code, 2, "the output folder does not exist", "create it", path=out)
    assert stdout == "" and time.perf_counter() - t0 < 2.0  # refused up front, no fit run


def test_output_under_a_file(good, tmp_path, capsys):
    out = good.parent / good.name / "cal.json"  # a file used as a folder
    code, _, err = run(["fit", good, "--out", out], capsys)
    assert_one_line_error(err, code, 2, "is a file, not a folder", path=out)


def test_output_is_a_folder(good, tmp_path, capsys):
    code, _, err = run(["fit", good, "--out", tmp_path], capsys)
    assert_one_line_error(err, code, 2, "is a folder", "give a file name", path=tmp_path)


def test_output_overwriting_an_input_is_refused(good, good_cal, capsys):
    before = good.read_bytes()
    code, _, err = run(["fit", good, "--out", good], capsys)
    assert_one_line_error(err, code, 2, "--out names an input file", path=good)
    code, _, err = run(["apply", good_cal, good, "--out", good], capsys)
    assert_one_line_error(err, code, 2, "--out names an input file", path=good, command="apply")
    assert good.read_bytes() == before


def test_output_in_a_read_only_folder_sysfs(good, capsys):
    """/sys refuses new files even to root (tests here run as root, for whom chmod does not protect a folder)."""
    folder = Path("/sys")
    if not folder.is_dir():
        pytest.skip("no /sys on this system")
    out = folder / "bayescal-cal.json"
    code, _, err = run(["fit", good, "--out", out], capsys)
    if code == 0:
        out.unlink()
        pytest.skip("/sys is writable here")
    assert_one_line_error(err, code, 2, f"cannot create a file in {folder}", "choose a writable folder", path=out)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores folder permissions; /sys covers the read-only case")
def test_output_in_a_read_only_folder_chmod(good, tmp_path, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        code, _, err = run(["fit", good, "--out", folder / "cal.json"], capsys)
        assert_one_line_error(err, code, 2, "Permission denied", path=folder / "cal.json")
    finally:
        folder.chmod(0o755)


# -- convergence, NaN, determinism -----------------------------------------------------------------------------------

def test_non_convergence_is_reported_and_writes_nothing(tmp_path, capsys):
    p = tmp_path / "cap.csv"
    simulate("mag", n=N, noise=0.02, coverage="cap", seed=3).to_csv(p)
    out = tmp_path / "cal.json"
    out.write_text("previous calibration\n")
    code, stdout, err = run(["fit", p, "--out", out, "--residual", "radial"], capsys)  # least squares runs off
    assert code == 1
    assert f"bayescal fit: error: {p}: no calibration (fit did not converge" in err
    assert f"nothing written to {out}" in err and "Traceback" not in err
    assert "converged: NO" in stdout and "calibration written" not in stdout
    assert out.read_text() == "previous calibration\n"


def test_nan_never_reaches_a_calibration_file(good_cal, tmp_path):
    cal = Calibration.load(good_cal)
    out = tmp_path / "cal.json"
    out.write_text("old\n")
    cal.offset = np.array([0.0, np.nan, 0.0])
    with pytest.raises(InputError, match="refusing to write a calibration whose offset is not finite"):
        cal.save(out)
    assert out.read_text() == "old\n" and list(tmp_path.iterdir()) == [out]
    cal = Calibration.load(good_cal)
    cal.sigma, cal.quality["coverage"] = math.inf, math.nan  # secondary values are written as null
    cal.objective = {"x": np.float32("nan")}
    cal.save(out)
    data = strict_json(out)
    assert data["fit"]["sigma"] is None and data["quality"]["coverage"] is None and data["objective"]["x"] is None


def test_fit_is_deterministic(good, tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert run(["fit", good, "--out", a], capsys)[0] == 0
    assert run(["fit", good, "--out", b], capsys)[0] == 0
    assert a.read_bytes() == b.read_bytes()
    s = simulate("mag", n=N, noise=0.01, seed=4)
    assert np.array_equal(simulate("mag", n=N, noise=0.01, seed=4).readings, s.readings)
    c1, c2 = bayescal.fit(s.readings, sensor="mag"), bayescal.fit(s.readings, sensor="mag")
    assert np.array_equal(c1.theta, c2.theta) and np.array_equal(c1.cov, c2.cov)


def test_debug_shows_the_traceback_before_or_after_the_command(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("")
    for argv in (["--debug", "fit", str(p)], ["fit", "--debug", str(p)], ["fit", str(p), "--debug"]):
        with pytest.raises(InputError, match="the file is empty"):
            main(argv)


def test_a_bug_is_still_one_line(good, capsys, monkeypatch):
    """A programming error (simulated: nothing in the code raises one on purpose) is one line, and --debug shows it."""
    import bayescal.runtime

    def broken(*a, **k):
        raise ZeroDivisionError("division by zero")

    monkeypatch.setattr(bayescal.runtime, "enable_compilation_cache", broken)
    code, _, err = run(["fit", good], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "internal error: ZeroDivisionError: division by zero; rerun with --debug" in err
    with pytest.raises(ZeroDivisionError):
        main(["fit", str(good), "--debug"])


# -- atomic writes ---------------------------------------------------------------------------------------------------

def test_failed_apply_leaves_the_previous_output(session, good_cal, tmp_path, capsys):
    p = tmp_path / "late_error.csv"
    p.write_text(csv_text(session.readings) + "1,2\n")  # the error is found after rows were written
    out = tmp_path / "calibrated.csv"
    out.write_text("previous output\n")
    code, _, err = run(["apply", good_cal, p, "--out", out], capsys)
    assert_one_line_error(err, code, 2, "expected 3 fields, found 2", path=p, line=N + 2, command="apply")
    assert out.read_text() == "previous output\n"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["calibrated.csv", "late_error.csv"]  # no temporary left


def test_written_files_get_ordinary_permissions(good, good_cal, tmp_path, capsys):
    mask = os.umask(0o022)
    os.umask(mask)
    out = tmp_path / "c.csv"
    assert run(["apply", good_cal, good, "--out", out], capsys)[0] == 0
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask  # not the 0600 of a temporary file
    out.chmod(0o640)
    assert run(["apply", good_cal, good, "--out", out], capsys)[0] == 0
    assert out.stat().st_mode & 0o777 == 0o640  # replacing a file keeps its permissions


def test_killed_during_apply_out_leaves_the_old_file_intact(million, good_cal, tmp_path):
    """SIGKILL while ``apply --out`` is writing: the old file is intact, never half-written."""
    out = tmp_path / "calibrated.csv"
    out.write_text("the previous, complete output\n")
    # at the lowest priority, so that this test's polling is not starved while the write runs (under a loaded run
    # the whole write once came and went between two polls)
    proc = subprocess.Popen([sys.executable, "-m", "bayescal.cli.main", "apply", str(good_cal), str(million), "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    os.setpriority(os.PRIO_PROCESS, proc.pid, 19)  # (not preexec_fn: a fork of a process running jax's threads)
    deadline = time.monotonic() + 60
    written = 0
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            temps = list(tmp_path.glob(".calibrated.csv.*.tmp"))
            try:
                written = temps[0].stat().st_size if temps else 0
            except FileNotFoundError:  # renamed into place between the two calls: the write is over
                break
            if written > 1_000_000:  # well into the write, far from its end (about 30 MB)
                break
            time.sleep(0.005)
        assert proc.poll() is None, f"apply ended before it could be killed: {proc.stderr.read()!r}"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL and written > 1_000_000
    assert out.read_text() == "the previous, complete output\n"
    # at worst a hidden temporary stays beside it; a second run replaces the file completely
    assert main(["apply", str(good_cal), str(million), "--out", str(out)]) == 0
    with open(out, "rb") as f:
        f.seek(-200, os.SEEK_END)
        tail = f.read().decode()
    assert tail.endswith("\n") and len(tail.splitlines()[-1].split(",")) == 3


def test_a_write_that_fails_midway_leaves_the_old_file_and_no_temporary(million, good_cal, tmp_path):
    """A real write error (the file-size limit, as a full disk would) during ``apply --out``."""
    out = tmp_path / "calibrated.csv"
    out.write_text("the previous, complete output\n")
    prog = ("import resource, signal, sys\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))\n"
            "from bayescal.cli.main import main\n"
            f"sys.exit(main(['apply', {str(good_cal)!r}, {str(million)!r}, '--out', {str(out)!r}]))\n")
    res = subprocess.run([sys.executable, "-c", prog], capture_output=True, text=True, timeout=120)
    assert_one_line_error(res.stderr, res.returncode, 2, "could not write the file (File too large)",
                          "a previous file there is unchanged", path=out, command="apply")
    assert out.read_text() == "the previous, complete output\n"
    assert [p.name for p in tmp_path.iterdir()] == ["calibrated.csv"]


def test_distinct_rows_counts_as_numpy_unique_does():
    from bayescal.readings.clean import distinct_rows

    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(1, 400))
        r = rng.integers(-2, 3, size=(n, 3)).astype(float) if trial % 2 else np.round(rng.normal(size=(n, 3)), 1)
        r[rng.random(n) < 0.2] *= -1.0  # -0.0 where a component is 0: the same row as 0.0
        assert distinct_rows(r) == len(np.unique(r, axis=0)), trial
