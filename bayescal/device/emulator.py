"""A device emulator: a pseudo-terminal that streams a simulated sensor being turned by hand.

``bayescal emulate`` opens a pseudo-terminal (``os.openpty``), prints the device
path to connect to (``bayescal record --port PATH``), and streams in real time,
until stopped, what an Adafruit/PJRC calibration sketch would print:

- ``--format raw``: MotionCal ``Raw:`` lines, 9 integers (accel 1/8192 g, gyro
  1/16 °/s, mag 0.1 µT), and every half second the sketch's ``Cal1:``/``Cal2:``
  lines showing the calibration it holds. A sensor not emulated (``--sensor
  accel`` or ``mag``) prints zeros, as a sketch without it would.
- ``--format csv``: a header (``ax,ay,az`` / ``mx,my,mz`` / both) and numeric
  lines in g and µT; the header is printed again every 5 s so that a recorder
  started later still learns the column names.

The sensor's distortion comes from :func:`bayescal.sim.sensor.random_truth` and
:func:`bayescal.sim.sensor.distort` (seeded), rescaled to the units of the
output (g for the accelerometer, µT for the magnetometer, whose field is
normalised to 1 as in the simulator); ``--truth FILE`` writes it as JSON
before streaming starts, so a test can compare a fit against it. The motion is
a hand-turned board: the body rate is an Ornstein–Uhlenbeck process (rms
``turn_rate`` °/s, correlation time 1 s), which carries gravity and the field
(dip 60°) across the whole sphere of directions in a few tens of seconds at the
default 90 °/s. Noise is Gaussian, ``noise`` × field per axis, isotropic in the
calibrated frame.

The emulator also listens: a MotionCal calibration packet written to the port
(``bayescal send``) is checked as the sketches check it; a good one is echoed
with "Wrote calibration" and shows in the following ``Cal1:``/``Cal2:`` lines.

The emulator keeps the slave side open and in raw mode, so the terminal stays
configured and readable between recorders (a pseudo-terminal whose slave is
not open drops what is written to it). While nobody reads, the terminal's
buffer fills and later lines are dropped whole, as a board with no host would;
a recorder flushes what is waiting when it opens the port.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import threading
import time
import tty
from pathlib import Path

import numpy as np

from bayescal import model as _model
from bayescal.device.motioncal_packet import PacketReceiver
from bayescal.files import write_atomic
from bayescal.pair.align import rotation_from_vector
from bayescal.sim.imu import simulate_imu
from bayescal.sim.sensor import distort, random_truth
from bayescal.sim.temperature import GYRO_SLOPE_DPS
from bayescal.vocabulary import RAW_COUNTS

GRAVITY = np.array([0.0, 0.0, 1.0])  # specific force at rest points up
DIP_DEG = 60.0
ACCEL_UNITS_PER_SIM_COUNT = 1 / 16384  # simulate's accelerometer counts -> g
MAG_UT_PER_SIM_COUNT = 0.15  # simulate's magnetometer counts -> uT
CAL_ECHO_PERIOD = 0.5  # s between Cal1:/Cal2: lines
HEADER_PERIOD = 5.0  # s between repeated CSV headers
MAX_BACKLOG = 4096  # bytes kept waiting while the terminal is full
WARM_TAU_S = 60.0  # time constant of a warming board (emulate --warm-up)
FOLLOW_NEAR = 10.0  # degrees: a followed suggestion this close is reached
FOLLOW_POLL = 0.25  # s between reads of the live view's /state


def rescale_truth(truth: dict, factor: float) -> dict:
    """The same distortion for readings multiplied by ``factor`` (``r' = factor · r``)."""

    off = np.asarray(truth["offset"]) * factor
    mat = np.asarray(truth["matrix"]) / factor
    theta = _model.theta_from(off, mat, truth["model"])
    d = _model.derived(theta, truth["model"], np)
    return {**{k: np.asarray(v) for k, v in d.items()}, "theta": np.asarray(theta), "model": truth["model"]}


class HandMotion:
    """A board turned by hand: orientation ``R`` (body -> world) driven by an OU body rate."""

    def __init__(self, rng, turn_rate_dps: float = 90.0, tau: float = 1.0):
        self.rng = rng
        self.sd = np.deg2rad(turn_rate_dps) / np.sqrt(3)
        self.tau = tau
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        self.R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                           [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                           [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
        self.omega = rng.normal(0, self.sd, 3)
        self.steps = 0

    def step(self, dt: float, steer=None):
        """Advance by ``dt``; returns (R, body rate in rad/s).

        ``steer = (world vector w, body target t)`` turns the board so that ``w`` seen from the board
        (``Rᵀ w``) moves towards ``t``: at the rms turning speed until within :data:`FOLLOW_NEAR`
        degrees, then the hand wanders slowly about it."""
        a = np.exp(-dt / self.tau)
        self.omega = a * self.omega + np.sqrt(1 - a * a) * self.rng.normal(0, self.sd, 3)
        rate = self.omega
        if steer is not None:
            v = self.R.T @ steer[0]
            cross = np.cross(v, steer[1])
            far = np.degrees(np.arctan2(np.linalg.norm(cross), float(v @ steer[1]))) > FOLLOW_NEAR
            rate = 0.3 * self.omega + (-cross / max(np.linalg.norm(cross), 1e-12) * self.sd * np.sqrt(3) if far else 0.0)
        self.R = self.R @ rotation_from_vector(rate * dt)
        self.steps += 1
        if self.steps % 1000 == 0:  # keep R a rotation
            u, _, vt = np.linalg.svd(self.R)
            self.R = u @ vt
        return self.R, self.omega


class Emulator:
    """Generates the lines; :func:`run` puts them on a pseudo-terminal in real time."""

    def __init__(self, sensor: str = "both", rate: float = 100.0, fmt: str = "raw", seed: int = 0,
                 noise: float = 0.01, turn_rate: float = 90.0, warm_up: tuple | None = None, temp_slope: float = 0.002,
                 gyro_temp_slope: float = GYRO_SLOPE_DPS):
        if sensor not in ("accel", "mag", "both", "imu"):
            raise ValueError("sensor must be accel, mag, both or imu")
        if fmt not in ("raw", "csv"):
            raise ValueError("format must be raw or csv")
        if not rate > 0:
            raise ValueError("rate must be positive")
        self.sensor, self.rate, self.fmt, self.seed, self.noise = sensor, float(rate), fmt, int(seed), float(noise)
        self.turn_rate = float(turn_rate)
        rng = np.random.default_rng(seed)
        # both truths are always drawn, so --sensor does not change the other's numbers
        self.truth = {"accel": rescale_truth(random_truth("accel", rng), ACCEL_UNITS_PER_SIM_COUNT),
                      "mag": rescale_truth(random_truth("mag", rng), MAG_UT_PER_SIM_COUNT)}
        self.sensors = {"both": ["accel", "mag"], "imu": ["accel", "gyro"]}.get(sensor, [sensor])
        self.imu = None
        if sensor == "imu":  # imu_tk's session: 50 s still, then hand motions between pauses, with a gyro truth
            self.imu = simulate_imu(rate_hz=self.rate, seed=self.seed)
            self.imu_row = 0
            self.truth["accel"] = rescale_truth(self.imu.truth["accel"], ACCEL_UNITS_PER_SIM_COUNT)
        self.motion = HandMotion(rng, turn_rate)
        self.rng = rng
        dip = np.deg2rad(DIP_DEG)
        self.field_world = np.array([np.cos(dip), 0.0, -np.sin(dip)])
        self.target = None  # (sensor, body direction) to turn towards: the live view's suggestion
        self.warm_up = None
        if warm_up is not None:  # a board warming after switch-on; the offsets follow by temp_slope of the field per °C
            if fmt != "csv":
                raise ValueError("--warm-up needs --format csv (Raw: lines have no temperature)")
            lo, hi = (float(v) for v in warm_up)
            signs = rng.choice([-1.0, 1.0], (2, 3)) * rng.uniform(0.5, 1.0, (2, 3))
            self.warm_up = {"from_c": lo, "to_c": hi, "tau_s": WARM_TAU_S, "reference_c": (lo + hi) / 2,
                            "offset_slope": {s: (temp_slope * signs[i] * np.mean(np.abs(self.truth[s]["scale"])))
                                             for i, s in enumerate(("accel", "mag"))}}
            if sensor == "imu":  # the gyro bias follows too, in °/s per °C (its own stream: the others keep theirs)
                self.warm_up["offset_slope"]["gyro"] = (gyro_temp_slope
                                                        * np.random.default_rng([self.seed, 20]).choice([-1.0, 1.0], 3))
        self.stored = {"accel_offset": np.zeros(3), "gyro_offset": np.zeros(3), "mag_offset": np.zeros(3),
                       "field": 50.0, "softiron": np.eye(3)}
        self.lines = 0

    def header(self) -> str:
        cols = {"accel": "ax,ay,az", "mag": "mx,my,mz", "gyro": "gx,gy,gz"}
        return ",".join(cols[s] for s in self.sensors) + (",temp_c" if self.warm_up is not None else "")

    def samples(self, n: int) -> dict:
        """``n`` consecutive readings: dict of (n, 3) arrays accel (g), mag (uT), gyro (deg/s)."""

        if self.imu is not None:  # the session, then its last pause held for as long as the stream runs
            a, b = self.imu.truth["intervals"][-1]
            i = self.imu_row + np.arange(n)
            i = np.where(i < b, i, a + (i - a) % (b - a))
            self.imu_row += n
            return {"accel": self.imu.accel[i] * ACCEL_UNITS_PER_SIM_COUNT, "gyro": self.imu.gyro[i],
                    "mag": np.zeros((n, 3))}
        dt = 1.0 / self.rate
        world = np.empty((n, 3, 3))
        gyro = np.empty((n, 3))
        target = self.target
        steer = None if target is None else ({"accel": GRAVITY, "mag": self.field_world}[target[0]], target[1])
        for i in range(n):
            r, w = self.motion.step(dt, steer)
            world[i], gyro[i] = r, np.rad2deg(w)
        out = {"gyro": gyro}
        for s, vec in (("accel", GRAVITY), ("mag", self.field_world)):
            c = np.einsum("nji,j->ni", world, vec)  # body = Rᵀ world; |c| = 1
            c = c + self.rng.normal(0, self.noise, c.shape)
            out[s] = distort(c, self.truth[s])
        return out

    def temperature(self, n: int) -> np.ndarray:
        """The board's temperature (°C) for the next ``n`` lines of a warming board (``from − to`` over τ)."""
        w = self.warm_up
        t = (self.lines + np.arange(n)) / self.rate
        return w["to_c"] - (w["to_c"] - w["from_c"]) * np.exp(-t / w["tau_s"]) + self.rng.normal(0, 0.05, n)

    def format_lines(self, n: int) -> str:
        d = self.samples(n)
        if self.warm_up is not None:
            temp = self.temperature(n)
            for s, slope in self.warm_up["offset_slope"].items():
                if s in self.sensors:
                    d[s] = d[s] + (temp - self.warm_up["reference_c"])[:, None] * slope[None, :]
        if self.fmt == "raw":
            a = np.rint(d["accel"] * RAW_COUNTS["accel"]).astype(np.int64) if "accel" in self.sensors else np.zeros((n, 3), np.int64)
            g = np.rint(d["gyro"] * 16).astype(np.int64)
            m = np.rint(d["mag"] * 10).astype(np.int64) if "mag" in self.sensors else np.zeros((n, 3), np.int64)
            rows = np.hstack([a, g, m])
            text = "".join("Raw:" + ",".join(map(str, r)) + "\r\n" for r in rows.tolist())
        else:
            parts = []
            if "accel" in self.sensors:
                parts.append([[f"{v:.6f}" for v in row] for row in d["accel"].tolist()])
            if "gyro" in self.sensors:
                parts.append([[f"{v:.4f}" for v in row] for row in d["gyro"].tolist()])
            if "mag" in self.sensors:
                parts.append([[f"{v:.4f}" for v in row] for row in d["mag"].tolist()])
            if self.warm_up is not None:
                parts.append([[f"{v:.3f}"] for v in temp.tolist()])
            text = "".join(",".join(sum((p[i] for p in parts), [])) + "\r\n" for i in range(n))
        self.lines += n
        return text

    def cal_lines(self) -> str:
        s = self.stored
        one = [*s["accel_offset"], *s["gyro_offset"], *s["mag_offset"], s["field"]]
        return ("Cal1:" + ",".join(f"{v:.3f}" for v in one) + "\r\n"
                + "Cal2:" + ",".join(f"{v:.4f}" for v in np.ravel(s["softiron"])) + "\r\n")

    def truth_json(self) -> dict:
        units = {"accel": "g", "mag": "uT"}
        out = {"format": "bayescal.device.emulator.truth", "version": 1, "seed": self.seed, "rate": self.rate,
               "line_format": self.fmt, "noise": self.noise, "turn_rate_dps": self.turn_rate,
               "dip_deg": DIP_DEG, "gyro_unit": "deg/s"}
        if self.warm_up is not None:
            out["warm_up"] = {k: v for k, v in self.warm_up.items() if k != "offset_slope"}
        for s in self.sensors:
            if self.warm_up is not None and s in self.warm_up["offset_slope"]:
                out.setdefault("offset_slope", {})[s] = self.warm_up["offset_slope"][s].tolist()
            if s == "gyro":
                g = self.imu.truth["gyro"]
                out["gyro"] = {k: (v if k == "unit" else np.asarray(v).tolist()) for k, v in g.items()}
                continue
            t = self.truth[s]
            out[s] = {"model": t["model"], "field": 1.0, "unit": units[s],
                      **{k: np.asarray(v).tolist() for k, v in t.items() if k != "model"}}
        return out


def follow(emu: Emulator, url: str, stop: threading.Event) -> threading.Thread:
    """Poll the live view's ``/state`` at ``url`` and turn the emulated board towards its suggestion
    (``emu.target``) until ``stop``; a view not (yet) answering leaves the hand wandering."""
    import urllib.request

    def poll():
        while not stop.is_set():
            try:
                with urllib.request.urlopen(url, timeout=1.0) as r:
                    sg = json.load(r).get("suggestion")
                if sg and sg.get("sensor") in ("accel", "mag"):
                    d = np.asarray(sg["direction"], dtype=float)
                    emu.target = (sg["sensor"], d / np.linalg.norm(d))
            except (OSError, ValueError, KeyError, TypeError):
                pass
            stop.wait(FOLLOW_POLL)

    t = threading.Thread(target=poll, name="bayescal-emulate-follow", daemon=True)
    t.start()
    return t


def open_pty():
    """A pseudo-terminal: (master fd, slave fd, slave path); the slave raw, the master non-blocking."""
    master, slave = os.openpty()
    tty.setraw(slave)
    fl = fcntl.fcntl(master, fcntl.F_GETFL)
    fcntl.fcntl(master, fcntl.F_SETFL, fl | os.O_NONBLOCK)
    return master, slave, os.ttyname(slave)


def run(emu: Emulator, truth_path=None, duration: float | None = None, announce=print, log=None) -> dict:
    """Stream ``emu`` on a new pseudo-terminal until ``duration`` s pass or Ctrl-C; returns counts.

    ``announce(path)`` is called once the terminal exists (and the truth file is
    written); ``log(message)`` reports received calibration packets. SIGTERM
    stops it like Ctrl-C.
    """

    restore = _stop_on_sigterm()
    master, slave, path = open_pty()
    if truth_path is not None:
        write_truth(emu, truth_path)
    announce(path)
    receiver = PacketReceiver()
    backlog = bytearray()
    sent = dropped = 0
    mid_line = False  # the backlog starts inside a line (a write took only part of it)
    t0 = time.monotonic()
    last_cal = last_header = None
    try:
        if emu.fmt == "csv":
            backlog += (emu.header() + "\r\n").encode()
            last_header = t0
        while True:
            now = time.monotonic()
            if duration is not None and now - t0 >= duration:
                break
            due = int((now - t0) * emu.rate) - sent
            if due > 0:
                due = min(due, int(emu.rate) + 1)  # after a stall, do not burst more than a second
                text = emu.format_lines(due)
                if emu.fmt == "raw" and (last_cal is None or now - last_cal >= CAL_ECHO_PERIOD):
                    text += emu.cal_lines()
                    last_cal = now
                if emu.fmt == "csv" and now - last_header >= HEADER_PERIOD:
                    text = emu.header() + "\r\n" + text
                    last_header = now
                backlog += text.encode()
                sent += due
            if backlog:
                try:
                    n = os.write(master, backlog)
                    mid_line = n > 0 and backlog[n - 1:n] != b"\n"
                    del backlog[:n]
                except BlockingIOError:
                    n = 0
                if n == 0 and len(backlog) > MAX_BACKLOG:  # nobody reads: drop whole lines, as a board would
                    keep = backlog.find(b"\n") + 1 if mid_line else 0
                    lost = backlog[keep:]
                    dropped += lost.count(b"\n")
                    del backlog[keep:]
            try:
                incoming = os.read(master, 4096)
            except BlockingIOError:
                incoming = b""
            except OSError as e:
                if e.errno != errno.EIO:
                    raise
                incoming = b""
            for packet in receiver.feed(incoming):
                emu.stored = packet
                backlog += b"Wrote calibration\r\n"
                if log:
                    log("received a calibration packet (CRC good): hard iron "
                        + ", ".join(f"{v:.3f}" for v in packet["mag_offset"]) + f" uT, field {packet['field']:.3f} uT")
            next_t = t0 + (sent + 1) / emu.rate
            time.sleep(min(0.01, max(0.0, next_t - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        os.close(master)
        os.close(slave)
        if restore is not None:
            signal.signal(signal.SIGTERM, restore)
    return {"path": path, "lines": sent - dropped, "dropped": dropped, "elapsed": time.monotonic() - t0,
            "bad_packets": receiver.bad}


def _stop_on_sigterm():
    """SIGTERM ends the stream like Ctrl-C (main thread only); returns the old handler."""
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


def write_truth(emu: Emulator, path) -> Path:
    """The truth JSON, written atomically (a reader never sees half of it)."""
    return write_atomic(path, json.dumps(emu.truth_json(), indent=2) + "\n")
