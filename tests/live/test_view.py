"""The live view end to end: bayescal emulate -> bayescal record --view (real processes, a real
pseudo-terminal, real HTTP), the page in headless Chromium, and bayescal view FILE."""

from __future__ import annotations

import fcntl
import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
import tty
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from bayescal.device.emulator import Emulator

from .browser import browser

ROOT = Path(__file__).resolve().parents[2]
ARTIFACTS = ROOT / "test-artifacts"  # screenshots, kept by CI, never committed


@pytest.fixture(scope="module")
def env():
    return {**os.environ, "PYTHONUNBUFFERED": "1"}  # the run's compilation cache (tests/conftest.py)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bayescal(args, env):
    return subprocess.Popen([sys.executable, "-m", "bayescal.cli.main", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def state(port, timeout=2.0):
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/state", timeout=timeout) as r:
            return json.load(r)
    except OSError:
        return None


def stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=60)  # it waits for the live fit in flight
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def not_blank(png: Path):
    import matplotlib.image

    img = matplotlib.image.imread(png)[..., :3]
    colours = len(np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0))
    return img.std() > 0.05 and colours > 200, (img.std(), colours)


def test_record_view_serves_state_and_the_page_live(tmp_path, env):
    """record --view with no target: the page is read while the recording runs (it stops only when told),
    so nothing here races the recording's end."""
    view_port = free_port()
    emu = bayescal(["emulate", "--seed", "3", "--duration", "150"], env)
    rec, d = None, None
    try:
        port = emu.stdout.readline().strip()
        out = tmp_path / "session.csv"
        rec = bayescal(["record", "--port", port, "--out", str(out), "--view", "--view-port", str(view_port)], env)
        d = browser()  # starts while the recorder does
        deadline = time.monotonic() + 30
        while state(view_port) is None and rec.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        d.get(f"http://127.0.0.1:{view_port}/")
        counts = []  # read until it has grown twice; under CI's load it once stood still for a second
        for _ in range(30):
            time.sleep(0.5)
            counts.append(int(d.find_element("id", "samples").text))
            if len(set(counts)) >= 3:
                break
        seen, deadline = [], time.monotonic() + 90  # the first fit compiles: slow under CI's load
        while time.monotonic() < deadline and rec.poll() is None:
            st = state(view_port)
            if st is not None:
                seen.append(st)
                if st["sensors"] and all(f.get("fitted") for f in st["sensors"].values()) and st["suggestion"]:
                    break
            time.sleep(0.3)
        panels, suggestion = "", ""
        while time.monotonic() < deadline and not (suggestion.startswith("Next: ") and "x-offset" in panels):
            time.sleep(0.3)  # the page draws the state a few events later
            panels = d.find_element("id", "panels").text
            suggestion = d.find_element("id", "suggestion-text").text
        coverage = d.find_element("id", "coverage").text
        ARTIFACTS.mkdir(exist_ok=True)
        shot = ARTIFACTS / "live-view.png"
        d.save_screenshot(str(shot))
    finally:
        if d is not None:
            d.quit()
        _, err = stop(rec) if rec is not None else (None, "")
        stop(emu)
    assert rec.returncode == 0, err
    assert "live view at http://127.0.0.1:" in err
    assert counts == sorted(counts) and len(set(counts)) >= 3, counts  # the count grows live
    samples = [s["samples"] for s in seen]
    assert samples == sorted(samples) and samples[-1] > samples[0], samples
    st = seen[-1]
    assert st["sensors"] and all(f.get("fitted") for f in st["sensors"].values()), st["sensors"]
    sg = st["suggestion"]
    assert sg["text"] and abs(np.linalg.norm(sg["direction"]) - 1) < 1e-6
    assert coverage.endswith("%") and int(coverage[:-1]) > 0, coverage
    assert "Accelerometer" in panels and "Magnetometer" in panels and "x-offset" in panels, panels
    assert suggestion.startswith("Next: "), suggestion
    ok, why = not_blank(shot)
    assert ok, why
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert len(rows) >= st["samples"]


def test_record_stops_at_the_target_sd(tmp_path, env):
    view_port = free_port()
    emu = bayescal(["emulate", "--seed", "3", "--duration", "200"], env)
    rec = None
    try:
        port = emu.stdout.readline().strip()
        out = tmp_path / "session.csv"
        t0 = time.monotonic()
        rec = bayescal(["record", "--port", port, "--out", str(out), "--view", "--view-port", str(view_port),
                        "--until-sd", "0.003"], env)  # strict: about 1 000 readings or more
        seen = []
        while rec.poll() is None and time.monotonic() - t0 < 150:  # ~15 s alone; a fit compiles 30 s under load
            st = state(view_port)
            if st is not None:
                seen.append(st)
            time.sleep(0.3)
        out_, err = rec.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if rec is not None and rec.poll() is None:
            stop(rec)
        stop(emu)
    assert rec.returncode == 0, err
    assert "every offset and scale standard error below the --until-sd target" in err, err
    assert took < 150, took
    samples = [s["samples"] for s in seen]
    assert samples and samples == sorted(samples), samples  # the first may be 0: polled before a reading
    # The fit that reached the target may be served for less than one poll before the command stops
    # (CI's runs saw none with a determined sd), and under load it can be the first fit: its figures
    # are the command's last line.
    final = dict(re.findall(r"(accel|mag) \w+, worst sd ([0-9.e+-]+)%", err))
    assert set(final) == {"accel", "mag"}, err
    final = {k: float(v) / 100 for k, v in final.items()}
    # printed to two significant digits (`.2g`): a sd just under the target prints as the target (a fresh clone's
    # run on 2026-12-25 printed 0.3 % for a fit whose sd was below 0.003, as the line before it said)
    assert max(final.values()) <= 0.003, final
    for s in seen:  # each state's sd_reached is its figures against the target; once reached, no fit
        fits = s["sensors"]  # follows: a state that reached it is the command's last line
        if fits and all(f.get("fitted") for f in fits.values()):
            worst = {k: np.inf if f["worst_sd_fraction"] is None else f["worst_sd_fraction"] for k, f in fits.items()}
            assert s["sd_reached"] == (max(worst.values()) < 0.003), s
            if s["sd_reached"]:
                assert all(abs(worst[k] - final[k]) <= 0.051 * final[k] for k in final), (worst, final)  # 2 digits
    assert not any(s["sd_reached"] for s in seen[:-1]) or seen[-1]["sd_reached"], [s["sd_reached"] for s in seen]
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert len(rows) >= samples[-1]


def test_no_line_is_lost_at_115200_baud_with_the_view_open(tmp_path, env):
    """A writer that behaves like a UART with a 4 KiB FIFO (it drops lines when the host does not read)
    sends 10 s of numbered lines at 115200 baud while the live fit compiles and runs and a client reads
    /events; every line must be in the file."""
    master, slave = os.openpty()
    tty.setraw(slave)
    fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
    view_port = free_port()
    out = tmp_path / "numbered.csv"
    rec = bayescal(["record", "--port", os.ttyname(slave), "--out", str(out), "--view", "--view-port",
                    str(view_port), "--sensor", "both"], env)
    emu = Emulator("both", 190, "csv", seed=8)
    d = emu.samples(1900)
    lines = [f"{i},{','.join(f'{v:.6f}' for v in a)},{','.join(f'{v:.4f}' for v in m)}\r\n"
             for i, (a, m) in enumerate(zip(d["accel"], d["mag"]))]
    data = ("t,ax,ay,az,mx,my,mz\r\n" + "".join(lines)).encode()
    events = None
    try:
        assert "live view at" in rec.stderr.readline()
        time.sleep(1.0)  # the port is open
        t0, sent, backlog, dropped = time.monotonic(), 0, bytearray(), 0
        while sent < len(data) or backlog:
            due = int((time.monotonic() - t0) * 11520) - sent  # bytes a 115200-baud line carries by now
            if due > 0:
                backlog += data[sent:sent + due]
                sent += min(due, len(data) - sent)
            try:
                if backlog:
                    del backlog[:os.write(master, backlog)]
            except BlockingIOError:
                pass
            if len(backlog) > 4096:
                dropped += 1
                break
            if events is None and time.monotonic() - t0 > 2:
                events = urllib.request.urlopen(f"http://127.0.0.1:{view_port}/events", timeout=5)
                events.read(100)
            time.sleep(0.005)
        time.sleep(1.0)
    finally:
        if events is not None:
            events.close()
        _, err = stop(rec)
        os.close(master)
        os.close(slave)
    assert dropped == 0, "the recorder fell more than 4 KiB behind"
    got = np.loadtxt(out, delimiter=",", skiprows=1)
    assert got[:, 1].astype(int).tolist() == list(range(len(lines))), err


def test_view_replays_a_recorded_file_through_the_same_page(tmp_path, env):
    emu = Emulator("both", 100, "csv", seed=5)
    d = emu.samples(1200)
    path = tmp_path / "recorded.csv"
    t = 1.7e9 + np.arange(1200) / 100.0
    np.savetxt(path, np.column_stack([t, d["accel"], d["mag"]]), delimiter=",", fmt="%.6f",
               header="t_host,ax,ay,az,mx,my,mz", comments="")
    view_port = free_port()
    proc = bayescal(["view", str(path), "--speed", "0", "--view-port", str(view_port)], env)
    try:
        deadline, st = time.monotonic() + 60, None
        while time.monotonic() < deadline:
            st = state(view_port)
            if st and st["sensors"] and all(f.get("fitted") for f in st["sensors"].values()):
                break
            time.sleep(0.3)
        assert st is not None and st["samples"] == 1200, st
        assert st["sensors"]["accel"]["fit_rows"] == 512 and st["suggestion"]
        with urllib.request.urlopen(f"http://127.0.0.1:{view_port}/events", timeout=5) as ev:
            t0, events = time.monotonic(), []
            while len(events) < 8 and time.monotonic() - t0 < 10:  # a stream, not one answer
                line = ev.readline()
                if line.startswith(b"data: "):
                    events.append(json.loads(line[6:]))
        assert len(events) == 8 and all(e["samples"] == 1200 for e in events), len(events)
        b = browser()
        try:
            b.get(f"http://127.0.0.1:{view_port}/")
            shown, deadline = None, time.monotonic() + 15  # the first event drawn; slow under CI's load
            while shown != "1200" and time.monotonic() < deadline:
                time.sleep(0.3)
                shown = b.find_element("id", "samples").text
            assert shown == "1200", shown
            assert b.find_element("id", "title").text == str(path)
        finally:
            b.quit()
    finally:
        _, err = stop(proc)
    assert proc.returncode == 0, err
    assert "replayed 1200 rows" in err


def test_the_emulator_follows_the_suggestion_to_the_target_sd(tmp_path, env):
    """emulate --follow reads /state and turns towards the suggestion; record's terminal line (its stderr
    is a terminal here) shows the live numbers and the suggestion as text."""
    view_port = free_port()
    emu = bayescal(["emulate", "--seed", "4", "--duration", "200", "--follow",
                    f"http://127.0.0.1:{view_port}/state"], env)
    term, term_slave = os.openpty()
    t0 = time.monotonic()
    try:
        port = emu.stdout.readline().strip()
        rec = subprocess.Popen([sys.executable, "-m", "bayescal.cli.main", "record", "--port", port, "--out",
                                str(tmp_path / "followed.csv"), "--view", "--view-port", str(view_port),
                                "--until-sd", "0.01"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=term_slave)
        os.close(term_slave)
        text = b""
        deadline = time.monotonic() + 160
        while time.monotonic() < deadline:
            r, _, _ = select.select([term], [], [], 1.0)
            if r:
                try:
                    chunk = os.read(term, 65536)
                except OSError:  # the recorder closed the terminal
                    break
                if not chunk:
                    break
                text += chunk
            elif rec.poll() is not None:
                break
        rec.wait(timeout=30)
    finally:
        os.close(term)
        stop(emu)
    text = text.decode("utf-8", "replace")
    assert rec.returncode == 0, text
    assert "below the --until-sd target" in text and time.monotonic() - t0 < 150  # by itself; 150 s under load, as above
    assert "next: " in text and "worst sd" in text, text[-2000:]  # the live line, and the one at the end


def test_view_errors_are_one_line(tmp_path, env):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    try:
        path = tmp_path / "s.csv"
        path.write_text("ax,ay,az\n0,0,1\n0,1,0\n1,0,0\n")
        r = subprocess.run([sys.executable, "-m", "bayescal.cli.main", "view", str(path), "--view-port",
                            str(busy.getsockname()[1])], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    finally:
        busy.close()
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "in use" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-m", "bayescal.cli.main", "record", "--port", "/dev/null", "--out",
                        str(tmp_path / "x.csv"), "--until-sd", "2"], cwd=ROOT, env=env, capture_output=True, text=True)
    assert r.returncode == 2 and "--until-sd takes a fraction" in r.stderr and not (tmp_path / "x.csv").exists()
