"""Serial capture against real pseudo-terminals, with pyserial on the slave side.

The "device" is the master side of an ``os.openpty()`` pair written by the test
(or by a writer subprocess, or by ``bayescal emulate``); the recorder opens the
slave path with pyserial at 115200 baud, exactly as it opens /dev/ttyUSB0.
"""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import subprocess
import sys
import textwrap
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pytest

from bayescal.cli.main import main
from bayescal.device import capture as bs
from bayescal.errors import InputError

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


# -- helpers -------------------------------------------------------------------

@pytest.fixture
def pty():
    """(master fd, slave path); the test keeps the slave open too, as the emulator does."""
    master, slave = os.openpty()
    tty.setraw(slave)
    yield master, os.ttyname(slave)
    for fd in (master, slave):
        try:
            os.close(fd)
        except OSError:
            pass


class Recorder:
    """``bs.record`` in a thread; ``start()`` returns once the port is open and has been quiet."""

    def __init__(self, path, out, **kw):
        self.opened = threading.Event()
        self.summary = self.error = None
        kw.setdefault("on_open", self.opened.set)
        self.thread = threading.Thread(target=self._run, args=(path, out), kwargs=kw, daemon=True)

    def _run(self, path, out, **kw):
        try:
            self.summary = bs.record(path, out, **kw)
        except BaseException as e:  # handed to the test
            self.error = e
        finally:
            self.opened.set()

    def start(self, settle=0.3):
        self.thread.start()
        assert self.opened.wait(10)
        time.sleep(settle)  # longer than the first read's timeout: the device starts while we listen
        return self

    def join(self, timeout=30):
        self.thread.join(timeout)
        assert not self.thread.is_alive(), "recorder did not stop"
        return self


def write_in_chunks(fd, data: bytes, sizes=(1, 7, 64, 333, 4096)):
    """Write like a UART/USB link: pieces of varying size, so lines split across reads."""
    i, k = 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        i += os.write(fd, data[i:i + n])
        k += 1


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def spawn(args, **kw):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([PY, *args], cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def readline(stream, timeout=20.0) -> str:
    r, _, _ = select.select([stream], [], [], timeout)
    assert r, "timed out waiting for a line"
    return stream.readline()


def wait_rows(path, n, timeout=10.0) -> int:
    deadline = time.monotonic() + timeout
    got = -1
    while time.monotonic() < deadline:
        if Path(path).exists():
            got = Path(path).read_bytes().count(b"\n") - 1
            if got >= n:
                return got
        time.sleep(0.05)
    return got


# A writer subprocess: opens its own pty (so killing it really closes the device),
# prints the path, waits for "go", writes N lines and half of one more, prints "done".
WRITER = textwrap.dedent("""
    import os, sys, tty
    n = int(sys.argv[1])
    master, slave = os.openpty()
    tty.setraw(slave)
    print(os.ttyname(slave), flush=True)
    sys.stdin.readline()
    data = "".join(f"{i},{i * 0.5:.1f},{-i * 0.25:.2f}\\r\\n" for i in range(n)).encode()
    os.write(master, b"ax,ay,az\\r\\n")
    view = memoryview(data)
    while view:
        view = view[os.write(master, view[:1000]):]
    os.write(master, b"999999,1.5")  # half a line: never completed
    print("done", flush=True)
    sys.stdin.readline()
""")


def writer_lines(n):
    return [[str(i), f"{i * 0.5:.1f}", f"{-i * 0.25:.2f}"] for i in range(n)]


# -- 10 000 lines, every one captured with identical values ---------------------

def test_ten_thousand_csv_lines_all_captured_identically(pty, tmp_path):
    master, path = pty
    rng = np.random.default_rng(4)
    vals = rng.normal(0, 500, (10_000, 3))
    lines = [[f"{a:.6f}", str(int(b)), f"{c:.3e}"] for a, b, c in vals]
    out = tmp_path / "s.csv"
    rec = Recorder(path, out, baud=115200, samples=10_000).start()
    t0 = time.monotonic()
    write_in_chunks(master, ("ax,ay,az\r\n" + "".join(",".join(r) + "\r\n" for r in lines)).encode())
    rec.join()
    took = time.monotonic() - t0
    assert rec.error is None, rec.error
    s = rec.summary
    assert (s.samples, s.stopped, s.skipped, s.first_line_dropped) == (10_000, "samples", 0, False)
    header, rows = read_csv(out)
    assert header == ["t_host", "ax", "ay", "az"]
    assert [r[1:] for r in rows] == lines  # the very text the device sent
    t = np.array([float(r[0]) for r in rows])
    assert np.all(np.diff(t) >= 0) and abs(t[0] - time.time()) < 60
    assert took < 20, f"10 000 lines took {took:.1f} s"


def test_ten_thousand_raw_lines_all_captured_in_physical_units(pty, tmp_path):
    master, path = pty
    rng = np.random.default_rng(5)
    ints = rng.integers(-9000, 9000, (10_000, 9))
    out = tmp_path / "raw.csv"
    rec = Recorder(path, out, samples=10_000).start()
    data = "".join("Raw:" + ",".join(map(str, r)) + "\r\n"
                   + ("Uni:0.1,0.2,9.8,0,0,0,20.1,3.3,-40\r\n" if i % 50 == 0 else "")
                   for i, r in enumerate(ints.tolist()))
    write_in_chunks(master, data.encode())
    rec.join()
    assert rec.error is None, rec.error
    assert (rec.summary.samples, rec.summary.skipped, rec.summary.ignored) == (10_000, 0, 200)
    header, rows = read_csv(out)
    assert header == ["t_host", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"]
    got = np.array([[float(x) for x in r[1:]] for r in rows])
    per_unit = np.array([8192] * 3 + [16] * 3 + [10] * 3)
    assert np.array_equal(got, ints / per_unit)  # bit for bit what bayescal.readings.formats makes of the Raw: log
    assert np.array_equal(np.rint(got * per_unit).astype(int), ints)


# -- garbage, partial and wrong-count lines --------------------------------------

def test_garbage_partial_and_wrong_count_lines_are_skipped_and_counted(pty, tmp_path):
    master, path = pty
    good = [[f"{i}.5", f"{-i}", f"{2 * i}.25"] for i in range(20)]
    g = [",".join(r).encode() + b"\r\n" for r in good]
    stream = (b"ax,ay,az\r\n" + b"".join(g[0:5])
              + b"\xff\xfe\x81\x00garbage\xc3\r\n" + g[5]  # unreadable bytes
              + b"1.0,2.0\r\n" + g[6]  # too few fields
              + b"1.0,2.0,3.0,4.0\r\n" + g[7]  # too many
              + b"1.0,abc,3.0\r\n" + g[8]  # not a number
              + b"nan,1,2\r\n" + g[9]  # not finite
              + b"\r\n# a comment\r\nUni:1,2,3\r\nWrote calibration\r\nax,ay,az\r\n" + g[10]  # not data: ignored
              + b"1.0,2.0,3.01.5,2.5,3.5\r\n" + g[11]  # two lines run together (a lost newline): "3.01.5"
              + b"12.5,3\r\n" + b"".join(g[12:20]))  # a line cut short
    out = tmp_path / "g.csv"
    rec = Recorder(path, out, duration=1.5).start()
    write_in_chunks(master, stream)
    rec.join()
    assert rec.error is None, rec.error
    s = rec.summary
    _, rows = read_csv(out)
    assert [r[1:] for r in rows] == good  # every valid neighbour kept, nothing else written
    assert (s.samples, s.wrong_count, s.unreadable, s.ignored) == (20, 3, 4, 5)
    text = s.text()
    assert "skipped 7 lines: 3 with the wrong number of fields, 4 unreadable" in text


def test_a_first_line_that_may_have_been_cut_is_dropped(pty, tmp_path):
    master, path = pty
    # the device was mid-line when the port opened: "-1234.5,6.25,7.5" arrives as "34.5,6.25,7.5"
    first = b"34.5,6.25,7.5\r\n"
    rest = [f"{i}.0,1.0,2.0" for i in range(10)]
    out = tmp_path / "p.csv"
    rec = Recorder(path, out, duration=1.0, sensor="mag",
                   on_open=lambda: os.write(master, first + "".join(r + "\r\n" for r in rest).encode()))
    rec.thread.start()
    rec.join()
    assert rec.error is None, rec.error
    header, rows = read_csv(out)
    assert header == ["t_host", "mx", "my", "mz"]
    assert [",".join(r[1:]) for r in rows] == rest
    assert rec.summary.first_line_dropped and "dropped the first line" in rec.summary.text()


def test_raw_lines_resynchronise_on_their_prefix(pty, tmp_path):
    master, path = pty
    lines = [",".join(str(i * 9 + k) for k in range(9)) for i in range(6)]
    stream = ("aw:1,2,3,4,5,6,7,8,9\r\n"  # cut inside the prefix: a labelled line, not a Raw: one
              + "".join(f"Raw:{x}\r\n" for x in lines[:3])
              + "Raw:1,2,3Raw:" + lines[3] + "\r\n"  # a cut line followed by a full one, no newline between
              + "Raw:1,2,3,4,5,6,7,8\r\n"  # 8 fields
              + "".join(f"Raw:{x}\r\n" for x in lines[4:]))
    out = tmp_path / "r.csv"
    rec = Recorder(path, out, duration=1.0).start()
    os.write(master, stream.encode())
    rec.join()
    _, rows = read_csv(out)
    per_unit = [8192] * 3 + [16] * 3 + [10] * 3
    assert [[round(float(v) * c) for v, c in zip(r[1:], per_unit)] for r in rows] == [
        [int(v) for v in x.split(",")] for x in lines]
    assert (rec.summary.wrong_count, rec.summary.unreadable, rec.summary.ignored) == (1, 0, 1)


# -- a device that goes away, a recorder that is stopped ---------------------------

def _start_writer_and_recorder(tmp_path, n):
    writer = spawn(["-c", WRITER, str(n)])
    port = readline(writer.stdout).strip()
    out = tmp_path / "k.csv"
    rec = spawn(["-m", "bayescal.cli.main", "record", "--port", port, "--out", str(out)])
    assert "recording from" in readline(rec.stderr)
    time.sleep(0.4)
    writer.stdin.write("go\n")
    writer.stdin.flush()
    assert readline(writer.stdout).strip() == "done"
    assert wait_rows(out, n) == n
    return writer, rec, out


def test_killing_the_writer_leaves_every_complete_line_and_a_nonzero_exit(tmp_path):
    n = 3000
    writer, rec, out = _start_writer_and_recorder(tmp_path, n)
    writer.kill()
    writer.wait(10)
    _, err = rec.communicate(timeout=20)
    assert rec.returncode == 3, err
    assert "the device disconnected" in err and f"holds the {n} complete rows received" in err
    assert "Traceback" not in err
    header, rows = read_csv(out)
    assert header == ["t_host", "ax", "ay", "az"]
    assert [r[1:] for r in rows] == writer_lines(n)  # the half line at the end is not there
    assert out.read_bytes().endswith(b"\n")


def test_sigint_to_the_recorder_ends_cleanly_with_every_line(tmp_path):
    n = 2000
    writer, rec, out = _start_writer_and_recorder(tmp_path, n)
    try:
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=20)
    finally:
        writer.kill()
        writer.wait(10)
    assert rec.returncode == 0, err
    assert f"recorded {n} samples" in err and "stopped by you" in err
    assert "the last line was cut off and not written" in err
    _, rows = read_csv(out)
    assert [r[1:] for r in rows] == writer_lines(n)


def test_a_killed_recorder_leaves_a_valid_file(tmp_path):
    n = 1500
    writer, rec, out = _start_writer_and_recorder(tmp_path, n)
    try:
        rec.kill()
        rec.communicate(timeout=20)
    finally:
        writer.kill()
        writer.wait(10)
    _, rows = read_csv(out)
    assert [r[1:] for r in rows] == writer_lines(n)


# -- clear errors ---------------------------------------------------------------------

def test_no_readable_lines_stops_with_the_baud_rate_hint(pty, tmp_path):
    master, path = pty
    out = tmp_path / "none.csv"
    stop = threading.Event()

    def wrong_baud():  # what 9600 baud looks like at 115200: high bytes, the odd newline
        rng = np.random.default_rng(1)
        while not stop.is_set():
            b = rng.integers(0x80, 0x100, 40, dtype=np.uint8).tobytes() + b"\n"
            os.write(master, b)
            time.sleep(0.01)

    t = threading.Thread(target=wrong_baud, daemon=True)
    rec = Recorder(path, out, wait=1.0).start(settle=0)
    t.start()
    rec.join()
    stop.set()
    t.join()
    assert isinstance(rec.error, InputError)
    assert str(rec.error).endswith("no readable lines at 115200 baud; try --baud 9600 or check the sketch")
    assert not out.exists()


def test_a_sketch_that_prints_only_messages_is_quoted(pty, tmp_path):
    master, path = pty
    rec = Recorder(path, tmp_path / "m.csv", wait=0.8, baud=9600).start()
    os.write(master, b"Adafruit AHRS - IMU Calibration!\r\nFailed to find sensors\r\n")
    rec.join()
    assert str(rec.error).endswith("no readable lines at 9600 baud (the device printed 'Failed to find sensors'); "
                                   "try --baud 115200 or check the sketch")


def test_absent_and_busy_ports_give_one_line_errors(pty, tmp_path, capsys):
    import serial

    assert main(["record", "--port", "/dev/ttyDOESNOTEXIST", "--out", str(tmp_path / "a.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["bayescal record: error: /dev/ttyDOESNOTEXIST: no such serial port; "
                   "plug the board in, or run 'bayescal ports' to list the ports"]
    _, path = pty
    holder = serial.Serial(path, 115200, exclusive=True)
    try:
        assert main(["record", "--port", path, "--out", str(tmp_path / "b.csv")]) == 2
    finally:
        holder.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the port is busy: another program has it open" in err[0]
    assert not (tmp_path / "a.csv").exists() and not (tmp_path / "b.csv").exists()


def test_an_existing_output_file_is_kept_unless_forced(pty, tmp_path):
    _, path = pty
    out = tmp_path / "old.csv"
    out.write_text("t_host,ax,ay,az\n1,2,3,4\n")
    with pytest.raises(InputError, match="the output file exists"):
        bs.record(path, out)
    assert out.read_text() == "t_host,ax,ay,az\n1,2,3,4\n"


# -- stopping rules -------------------------------------------------------------------

def test_until_covered_stops_when_the_sphere_is_covered(pty, tmp_path):
    master, path = pty
    rng = np.random.default_rng(2)
    u = rng.normal(size=(6000, 3))
    u = 0.5 + u / np.linalg.norm(u, axis=1, keepdims=True)  # an offset sphere
    out = tmp_path / "c.csv"
    rec = Recorder(path, out, sensor="accel", until_covered=0.9).start()
    for i in range(0, 6000, 100):  # 2000 lines/s
        try:
            os.write(master, "".join(f"{a:.5f},{b:.5f},{c:.5f}\r\n" for a, b, c in u[i:i + 100]).encode())
        except OSError:
            break
        if not rec.thread.is_alive():
            break
        time.sleep(0.05)
    rec.join()
    assert rec.error is None, rec.error
    s = rec.summary
    assert s.stopped == "covered" and s.coverage["accel"] >= 0.9
    assert bs.MIN_SAMPLES_COVERED <= s.samples < 6000
    header, rows = read_csv(out)
    assert header == ["t_host", "ax", "ay", "az"] and len(rows) == s.samples


def test_duration_stops_on_time(pty, tmp_path):
    master, path = pty
    out = tmp_path / "d.csv"
    rec = Recorder(path, out, duration=0.8).start(settle=0.2)
    for i in range(20):
        os.write(master, f"{i},0,0,0,0,0\r\n".encode())
        time.sleep(0.02)
    rec.join()
    assert rec.summary.stopped == "duration" and 0.8 <= rec.summary.elapsed < 2.0
    header, rows = read_csv(out)
    assert header == ["t_host", "ax", "ay", "az", "mx", "my", "mz"] and len(rows) == 20


# -- line formats (no terminal needed) ------------------------------------------------

def _parse(lines, **kw):
    p = bs.LineParser(**kw)
    rows = []
    for ln in lines:
        rows += p.feed(ln, 0.0)
    rows += p.finish()
    return p, [r for _, r in rows]


@pytest.mark.parametrize("lines, kw, columns", [
    (["Acc_X;Acc_Y;Acc_Z;Mag_X;Mag_Y;Mag_Z", "1;2;3;4;5;6"], {}, ["ax", "ay", "az", "mx", "my", "mz"]),
    (["time_ms,mag_x_uT,mag_y_uT,mag_z_uT", "5,1,2,3"], {}, ["time_ms", "mx", "my", "mz"]),
    (["ax [g],ay [g],az [g]", "1,2,3"], {}, ["ax", "ay", "az"]),
    (["x y z", "1 2 3"], {"sensor": "mag"}, ["mx", "my", "mz"]),
    (["t,x,y,z", "0.1,1,2,3"], {}, ["t", "x", "y", "z"]),
    (["1,2,3"] * 3, {}, ["x", "y", "z"]),
    (["1\t2\t3"] * 3, {"sensor": "accel"}, ["ax", "ay", "az"]),
    (["5,1,2,3"] * 3, {"sensor": "accel"}, ["t", "ax", "ay", "az"]),
    (["1,2,3,4,5,6,7,8,9"] * 3, {}, list(bs.RAW_COLUMNS)),
    (["1,2,3,4,5,6"] * 2, {"columns": ["ax", "ay", "az", "gx", "gy", "gz"]}, ["ax", "ay", "az", "gx", "gy", "gz"]),
    (["Adafruit AHRS - IMU Calibration!", "Raw:1,2,3,4,5,6,7,8,9"], {}, list(bs.RAW_COLUMNS)),
])
def test_formats_are_detected(lines, kw, columns):
    p, rows = _parse(lines, **kw)
    assert p.columns == columns and len(rows) == len(lines) - (1 if not lines[0][0].isdigit() else 0)


def test_headerless_columns_settle_on_three_agreeing_lines():
    p, rows = _parse(["1,2,3", "4,5", "6,7,8", "9,10,11", "12,13,14"])
    assert p.columns == ["x", "y", "z"] and rows == [["1", "2", "3"], ["6", "7", "8"], ["9", "10", "11"],
                                                      ["12", "13", "14"]]
    assert p.wrong_count == 1


def test_an_unnameable_column_count_asks_for_columns():
    with pytest.raises(InputError, match="prints 5 numbers a line.*--columns"):
        _parse(["1,2,3,4,5"] * 3)


def test_ports_lists_ports_or_says_there_are_none(capsys):
    assert main(["ports"]) == 0
    assert capsys.readouterr().out.strip()


# -- emulate -> record -> fit ---------------------------------------------------------

def test_emulate_record_fit_recovers_the_truth(tmp_path):
    from bayescal.readings.formats import read_readings

    truth_path = tmp_path / "truth.json"
    emu = spawn(["-m", "bayescal.cli.main", "emulate", "--rate", "1000", "--turn-rate", "720", "--seed", "3",
                 "--truth", str(truth_path), "--duration", "60"])
    try:
        port = readline(emu.stdout).strip()
        out = tmp_path / "emu.csv"
        s = bs.record(port, out, samples=4000)
    finally:
        emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=20)
    assert s.samples == 4000 and s.skipped == 0 and s.format == "raw"
    truth = json.loads(truth_path.read_text())
    r = read_readings(out)
    import bayescal

    for sensor in ("accel", "mag"):
        t = truth[sensor]
        cal = bayescal.fit(r.data(sensor), sensor=sensor)
        assert cal.converged and cal.model == t["model"]
        for key in ("offset", "matrix"):
            err = np.abs(np.asarray(getattr(cal, key)) - np.asarray(t[key]))
            se = np.asarray(cal.uncertainty[key])
            mask = se > 0  # entries fixed by the gauge have no error
            assert np.all(err[mask] < 4 * se[mask]), (sensor, key, err / np.where(mask, se, 1))
            assert np.all(err[~mask] < 1e-9)


def test_emulate_record_fit_closes_without_flags(tmp_path, capsys):
    """The capture loop: emulate -> record (host times strictly increasing) -> fit FILE, with no flags and
    with --sensor both; a hand-turned session has no pauses, so the accelerometer uses its calmer rows."""
    from bayescal.cli.main import main

    emu = spawn(["-m", "bayescal.cli.main", "emulate", "--rate", "200", "--seed", "5", "--duration", "60"])
    try:
        port = readline(emu.stdout).strip()
        out = tmp_path / "session.csv"
        bs.record(port, out, samples=3000)
    finally:
        emu.send_signal(signal.SIGINT)
        emu.communicate(timeout=20)
    t = np.loadtxt(out, delimiter=",", skiprows=1, usecols=0)
    assert len(t) == 3000 and np.all(np.diff(t) > 0)
    rc = main(["fit", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "calibrating both together" in cap.err and "no pauses found" in cap.out
    for sensor in ("both", "mag"):
        rc = main(["fit", str(out), "--sensor", sensor])
        assert rc == 0, (sensor, capsys.readouterr().err)


@pytest.mark.parametrize("fmt, sensor, header", [
    ("raw", "accel", ["t_host", *bs.RAW_COLUMNS]),
    ("csv", "mag", ["t_host", "mx", "my", "mz"]),
    ("csv", "both", ["t_host", "ax", "ay", "az", "mx", "my", "mz"]),
])
def test_the_emulator_streams_what_its_truth_says(tmp_path, fmt, sensor, header):
    truth_path = tmp_path / "truth.json"
    emu = spawn(["-m", "bayescal.cli.main", "emulate", "--format", fmt, "--sensor", sensor, "--rate", "400",
                 "--seed", "9", "--truth", str(truth_path), "--duration", "30"])
    try:
        port = readline(emu.stdout).strip()
        # the header printed before the port opened is gone: --sensor names 3 headerless columns
        s = bs.record(port, tmp_path / "e.csv", samples=300, sensor=None if sensor == "accel" else sensor)
    finally:
        emu.terminate()  # SIGTERM ends it cleanly too
        _, err = emu.communicate(timeout=20)
    assert emu.returncode == 0 and "sent" in err
    got, rows = read_csv(tmp_path / "e.csv")
    assert got == header and len(rows) == 300 and s.skipped == 0
    data = np.array([[float(x) for x in r[1:]] for r in rows])
    truth = json.loads(truth_path.read_text())
    for name, cols in (("accel", ["ax", "ay", "az"]), ("mag", ["mx", "my", "mz"])):
        idx = [header.index(c) - 1 for c in cols if c in header]
        if not idx:
            continue
        if name not in truth:  # not emulated: a sketch without that sensor prints zeros
            assert np.all(data[:, idx] == 0) and name not in s.coverage
            continue
        t = truth[name]
        c = (data[:, idx] - np.asarray(t["offset"])) @ np.asarray(t["matrix"]).T
        norm = np.linalg.norm(c, axis=1)
        assert abs(norm.mean() - 1) < 0.003 and 0.007 < norm.std() < 0.013  # noise 0.01 of the field


def test_two_headerless_lines_are_still_written_at_the_end(pty, tmp_path):
    master, path = pty
    rec = Recorder(path, tmp_path / "two.csv", duration=0.8, sensor="accel").start()
    os.write(master, b"1,2,3\r\n4,5,6\r\n")  # too few to settle the column count while recording
    rec.join()
    assert rec.error is None, rec.error
    header, rows = read_csv(tmp_path / "two.csv")
    assert header == ["t_host", "ax", "ay", "az"] and [r[1:] for r in rows] == [["1", "2", "3"], ["4", "5", "6"]]
