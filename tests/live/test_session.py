"""The live fit: readings in, the state of the page and /state out."""

from __future__ import annotations

import json
import time

import numpy as np

from bayescal.device.emulator import Emulator
from bayescal.live.replay import replay
from bayescal.live.session import BUCKETS, LiveSession, fit_rows, subsample
from bayescal.readings.formats import read_readings

KEYS = {"offset", "offset_sd", "scale", "scale_sd", "verdict", "heading_error_deg", "reasons", "motioncal",
        "regions", "coverage", "misalignment", "misalignment_sd", "offset_sd_fraction", "scale_sd_fraction"}


def _feed(session, emu, n, chunk=50):
    for _ in range(n // chunk):
        d = emu.samples(chunk)
        session.add({"accel": d["accel"], "mag": d["mag"]}, chunk)


def test_the_state_has_every_key_and_the_sd_falls_as_readings_arrive():
    emu = Emulator("both", 100, "raw", seed=4)
    s = LiveSession(until_sd=0.01)
    sds, covers = [], []
    for n in (150, 600, 2100):
        _feed(s, emu, n - s.samples)
        assert s.update()
        st = json.loads(json.dumps(s.state(points=True), allow_nan=False))  # plain JSON, no inf or NaN
        assert st["samples"] == n and set(st["sensors"]) == {"accel", "mag"}
        for sensor, f in st["sensors"].items():
            assert f["fitted"], f
            assert KEYS <= set(f), KEYS - set(f)
            assert f["fit_rows"] == fit_rows(n) and len(f["regions"]) == 100
            assert len(f["points"]) == min(n, 1500) and np.allclose(np.linalg.norm(f["points"], axis=1), 1, atol=2e-3)
        assert st["sensors"]["accel"]["heading_error_deg"] is None  # a bound only for the compass
        if n > 150:
            assert 0 < st["sensors"]["mag"]["heading_error_deg"] < 5
        assert st["suggestion"]["sensor"] in ("accel", "mag") and st["suggestion"]["text"]
        sds.append(max(np.inf if v is None else v for f in st["sensors"].values() for v in f["offset_sd_fraction"]))
        covers.append(st["coverage"])
    assert sds[0] > sds[1] > sds[2], sds
    assert covers == sorted(covers) and 0 < covers[1] < covers[-1] <= 1
    assert s.update() is False  # nothing new: no refit


def test_until_sd_is_reached_and_says_so():
    emu = Emulator("both", 100, "raw", seed=2)
    s = LiveSession(until_sd=0.01)
    assert not s.sd_reached() and s.worst_sd_fraction() == float("inf")
    while not s.sd_reached() and s.samples < 6000:
        _feed(s, emu, 100)
        s.update()
    assert s.sd_reached() and s.samples < 6000
    st = s.state()
    assert st["sd_reached"] and st["worst_sd_fraction"] < 0.01
    for f in st["sensors"].values():
        assert max(f["offset_sd_fraction"] + f["scale_sd_fraction"]) < 0.01
    fits = s.fits  # reached: the capture stops, so the thread fits nothing more (that would delay its end)
    s.start()
    try:
        for _ in range(4):
            _feed(s, emu, 100)
            time.sleep(2 * s.interval)
    finally:
        s.stop()
    assert s.fits == fits and s.state()["samples"] == st["samples"] + 400


def test_a_sensor_that_prints_zeros_is_not_fitted_and_too_few_rows_wait():
    emu = Emulator("accel", 100, "raw", seed=1)
    s = LiveSession()
    d = emu.samples(100)
    s.add({"accel": d["accel"], "mag": np.zeros((100, 3))}, 100)
    s.update()
    st = s.state()
    assert list(st["sensors"]) == ["accel"]
    assert not st["sensors"]["accel"]["fitted"] and "128" in st["sensors"]["accel"]["status"]
    assert st["suggestion"] is None and not st["sd_reached"]


def test_a_still_board_is_told_so_not_fitted():
    rng = np.random.default_rng(0)
    s = LiveSession()
    s.add({"accel": np.array([0.01, -0.02, 1.0]) + rng.normal(0, 1e-3, (300, 3))}, 300)
    s.update()
    f = s.state()["sensors"]["accel"]
    assert not f["fitted"] and "did not move" in f["status"], f["status"]


def test_buckets_and_the_subsample():
    assert [fit_rows(n) for n in (127, 128, 511, 512, 5000, 10 ** 6)] == [0, 128, 128, 512, 2048, BUCKETS[-1]]
    x = np.arange(3000.0)[:, None] * np.ones(3)
    sub = subsample(x, 512)
    assert len(sub) == 512 and sub[0, 0] == 0 and sub[-1, 0] == 2999 and np.all(np.diff(sub[:, 0]) > 0)


def test_the_background_thread_fits_while_rows_arrive():
    emu = Emulator("both", 100, "raw", seed=6)
    s = LiveSession(interval=0.05).start()
    try:
        _feed(s, emu, 600)
        deadline = time.monotonic() + 60
        while not s.caught_up() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.caught_up() and s.error is None
        assert all(f["fitted"] for f in s.state()["sensors"].values())
    finally:
        s.stop()


def test_replay_feeds_a_recorded_file_at_its_pace(tmp_path):
    emu = Emulator("both", 100, "csv", seed=3)
    d = emu.samples(300)
    t = 1.7e9 + np.arange(300) / 300.0  # recorded at 300 Hz: one second
    path = tmp_path / "s.csv"
    np.savetxt(path, np.column_stack([t, d["accel"], d["mag"]]), delimiter=",", fmt="%.6f",
               header="t_host,ax,ay,az,mx,my,mz", comments="")
    readings = read_readings(path)
    s = LiveSession()
    t0 = time.monotonic()
    assert replay(readings, s, speed=2.0) == 300
    took = time.monotonic() - t0
    assert 0.35 < took < 2.0, took  # half a second at twice the speed
    assert s.samples == 300
    s2 = LiveSession()
    t0 = time.monotonic()
    assert replay(readings, s2, speed=0) == 300 and time.monotonic() - t0 < 0.3
    s2.update()
    assert s2.state()["sensors"]["mag"]["fitted"]


def test_unnamed_xyz_columns_are_told_apart_by_their_radius():
    emu = Emulator("both", 100, "raw", seed=7)
    d = emu.samples(200)
    for data, sensor in ((d["accel"], "accel"), (d["mag"], "mag")):
        s = LiveSession()
        s.add({"xyz": data}, len(data))
        s.update()
        assert list(s.state()["sensors"]) == [sensor]
