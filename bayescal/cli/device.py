"""``bayescal ports | record | emulate | send``: talking to a board over a serial port.

Exit codes as for the rest of the CLI (0 success, 2 bad input, a missing or busy
port, or nothing readable), plus 3 when the device disconnects during a
capture (the file then holds every complete line received) or does not store
a calibration it was sent.
"""

from __future__ import annotations

import os
import sys

from bayescal.cli.view import add_view_options, start_view


def register(sub) -> None:
    p = sub.add_parser("ports", help="list the serial ports",
                       description="List the serial ports pyserial finds, with their descriptions.")
    p.set_defaults(func=run_ports)

    p = sub.add_parser("record", help="capture sensor lines from a serial port to CSV",
                       description="Record a board's sensor lines (MotionCal Raw: lines, CSV with a header, or plain "
                                   "numeric columns) to CSV with a host timestamp column t_host. Every complete line "
                                   "is written as it arrives; stop with Ctrl-C, or with --samples, --duration, "
                                   "--until-covered or --until-sd. --view serves a live page: the sphere filling, "
                                   "the live fit with its standard errors and the next orientation to record.")
    p.add_argument("--port", required=True, help="serial port, e.g. /dev/ttyUSB0, /dev/ttyACM0 or COM3")
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    p.add_argument("--format", dest="fmt", choices=("auto", "raw", "csv"), default="auto",
                   help="line format (default: detect)")
    p.add_argument("--sensor", choices=("accel", "mag", "both"),
                   help="which sensor the lines hold (names 3 headerless columns; chooses the coverage shown)")
    p.add_argument("--columns", help="names for headerless numeric columns, e.g. ax,ay,az,gx,gy,gz")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--samples", type=int, metavar="N", help="stop after N samples")
    p.add_argument("--until-covered", type=float, nargs="?", const=0.9, metavar="FRACTION",
                   help="stop when the sphere of directions is covered to FRACTION (default 0.9 = 90%% of 100 regions)")
    p.add_argument("--until-sd", type=float, metavar="FRACTION",
                   help="stop when every offset and scale standard error of the live fit is below FRACTION of the "
                        "field (e.g. 0.01); runs the live fit")
    p.add_argument("--wait", type=float, default=5.0, metavar="S",
                   help="give up when no readable line arrives in S seconds (default 5)")
    p.add_argument("--view", action="store_true",
                   help="serve the live page at http://127.0.0.1:8765/ (see --view-port) while recording")
    add_view_options(p)
    p.add_argument("--out", required=True, help="CSV file to write")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--quiet", action="store_true", help="no live display")
    p.set_defaults(func=run_record)

    p = sub.add_parser("emulate", help="a pseudo-terminal streaming a simulated sensor turned by hand",
                       description="Open a pseudo-terminal, print its path, and stream a simulated sensor being "
                                   "turned by hand in real time until stopped (Ctrl-C). Try: bayescal emulate & "
                                   "bayescal record --port PATH --out s.csv --until-covered")
    p.add_argument("--sensor", choices=("accel", "mag", "both", "imu"), default="both",
                   help="sensors to emulate (default both); imu: an accelerometer and a gyroscope with a gyro truth, "
                        "in imu_tk's session (50 s still, then 36 hand motions between pauses; bayescal fit --sensor imu)")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="lines per second (default 100)")
    p.add_argument("--format", dest="fmt", choices=("raw", "csv"), default="raw",
                   help="MotionCal Raw: lines (default) or CSV with a header")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor's distortion, noise and motion")
    p.add_argument("--noise", type=float, default=0.01, help="noise sd as a fraction of the field (default 0.01)")
    p.add_argument("--turn-rate", type=float, default=90.0, metavar="DEG_PER_S",
                   help="rms turning speed of the hand (default 90)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until stopped)")
    p.add_argument("--truth", metavar="FILE", help="write the emulated sensor's true calibration here as JSON")
    p.add_argument("--warm-up", metavar="FROM:TO",
                   help="a board warming from FROM to TO °C (time constant 60 s), its offsets following by "
                        "--temp-slope; CSV lines gain temp_c (needs --format csv); the truth holds the slopes")
    p.add_argument("--temp-slope", type=float, default=0.002,
                   help="with --warm-up: offset drift per °C as a fraction of the field")
    p.add_argument("--gyro-temp-slope", type=float, default=None, metavar="DPS",
                   help="with --warm-up and --sensor imu: gyro bias drift in °/s per °C (default 0.02; 0 for a "
                        "drift-free twin)")
    p.add_argument("--follow", metavar="URL",
                   help="turn the board towards the live view's suggestion, read from URL (e.g. "
                        "http://127.0.0.1:8765/state of 'bayescal record --view')")
    p.set_defaults(func=run_emulate)

    p = sub.add_parser("send", help="write a calibration to a MotionCal-compatible sketch",
                       description="Send MotionCal's 68-byte calibration packet so an Adafruit/PJRC sketch stores "
                                   "the calibration. Give a magnetometer calibration, optionally with an "
                                   "accelerometer one (its offsets only).")
    p.add_argument("calibrations", nargs="+", metavar="CAL", help="calibration JSON file(s) from 'bayescal fit --out'")
    p.add_argument("--port", help="serial port of the board")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--ut-per-unit", type=float, default=1.0,
                   help="uT per unit of the magnetometer readings fitted (default 1: readings in uT, as recorded from "
                        "Raw: lines; 0.1 for the raw Raw: integers)")
    p.add_argument("--g-per-unit", type=float, default=1.0, help="g per unit of the accelerometer readings (default 1)")
    p.add_argument("--field-ut", type=float,
                   help="local field strength in uT: the sketch's output is then in uT at this strength "
                        "(default: MotionCal's unit-determinant soft iron)")
    p.add_argument("--wait", type=float, default=3.0, metavar="S", help="listen S seconds for the sketch's confirmation")
    p.add_argument("--packet-out", metavar="FILE", help="also write the 68 bytes to FILE")
    p.set_defaults(func=run_send)


def run_ports(args) -> int:
    from bayescal.device.capture import list_ports

    ports = list_ports()
    if not ports:
        print("no serial ports found (plug the board in; emulated ports from 'bayescal emulate' are not listed)")
        return 0
    width = max(len(d) for d, _, _ in ports)
    for dev, desc, hwid in ports:
        extra = f"  [{hwid}]" if hwid and hwid != "n/a" else ""
        print(f"{dev:<{width}}  {desc}{extra}")
    return 0


class _Live:
    """The live status line on stderr (only when stderr is a terminal)."""

    def __init__(self, stream):
        self.stream, self.width = stream, 0

    def __call__(self, st: dict):
        import shutil

        cov = "  ".join(f"{k} {100 * v:3.0f}%" for k, v in st["coverage"].items())
        text = (f"{st['samples']:8d} samples  {st['rate']:7.1f}/s  skipped {st['skipped']}"
                + (f"  coverage {cov}" if cov else "") + (f"  {st['live']}" if st.get("live") else ""))
        text = text[:max(20, shutil.get_terminal_size((200, 24)).columns - 1)]  # one line, or \r cannot redraw it
        self.stream.write("\r" + text.ljust(self.width))
        self.stream.flush()
        self.width = len(text)

    def clear(self):
        if self.width:
            self.stream.write("\r" + " " * self.width + "\r")
            self.stream.flush()


def run_record(args) -> int:
    from bayescal.device.capture import record
    from bayescal.errors import DeviceError, InputError

    columns = [c.strip() for c in args.columns.split(",") if c.strip()] if args.columns else None
    if args.until_sd is not None and not 0 < args.until_sd < 1:
        raise InputError(f"--until-sd takes a fraction of the field between 0 and 1, not {args.until_sd!r}",
                         hint="e.g. --until-sd 0.01 for 1 %")
    live = _Live(sys.stderr) if (not args.quiet and sys.stderr.isatty()) else None
    session = server = None
    if args.view or args.until_sd is not None:
        from bayescal.live.session import LiveSession
        from bayescal.runtime import enable_compilation_cache

        enable_compilation_cache()
        session = LiveSession(until_sd=args.until_sd)
        if args.view:  # before the port opens: a busy view port is an error before anything is recorded
            server = start_view(session, args, title=f"recording {args.port} → {os.path.basename(args.out)}")

    def on_open():
        print(f"bayescal record: recording from {args.port} at {args.baud} baud to {args.out}; stop with Ctrl-C",
              file=sys.stderr, flush=True)
        if session is not None:
            session.start()

    try:
        summary = record(args.port, args.out, baud=args.baud, fmt=args.fmt, sensor=args.sensor, columns=columns,
                         duration=args.duration, samples=args.samples, until_covered=args.until_covered,
                         wait=args.wait, force=args.force, progress=live, on_open=on_open, live=session)
    except DeviceError as e:
        if live:
            live.clear()
        if e.summary is not None:
            print(e.summary.text(), file=sys.stderr)
        raise
    finally:
        if live:
            live.clear()
        if session is not None:
            session.stop()
        if server is not None:
            server.stop()
    print(summary.text(), file=sys.stderr)
    if session is not None and session.fits:
        print(f"live fit at the end: {session.line()}", file=sys.stderr)
    return 0


def run_emulate(args) -> int:
    from bayescal.device.emulator import Emulator, run
    from bayescal.errors import InputError

    warm_up = None
    if args.warm_up is not None:
        try:
            warm_up = tuple(float(v) for v in args.warm_up.split(":"))
            assert len(warm_up) == 2
        except (ValueError, AssertionError):
            raise InputError(f"--warm-up FROM:TO in °C, not {args.warm_up!r}", hint="e.g. --warm-up 20:45") from None
    if args.gyro_temp_slope is not None and (warm_up is None or args.sensor != "imu"):
        raise InputError("--gyro-temp-slope needs --warm-up FROM:TO and --sensor imu",
                         hint="e.g. --sensor imu --format csv --warm-up 20:45")
    try:
        extra = {} if args.gyro_temp_slope is None else {"gyro_temp_slope": args.gyro_temp_slope}
        emu = Emulator(args.sensor, args.rate, args.fmt, args.seed, args.noise, args.turn_rate, warm_up=warm_up,
                       temp_slope=args.temp_slope, **extra)
    except ValueError as e:
        raise InputError(str(e)) from None

    def announce(path):
        print(path, flush=True)
        print(f"bayescal emulate: {'+'.join(emu.sensors)} as {'Raw:' if args.fmt == 'raw' else 'CSV'} lines at "
              f"{args.rate:g} Hz on {path}; record with: bayescal record --port {path} --out session.csv; "
              "stop with Ctrl-C", file=sys.stderr, flush=True)

    stop_following = None
    if args.follow:
        import threading

        from bayescal.device.emulator import follow

        stop_following = threading.Event()
        follow(emu, args.follow, stop_following)
    try:
        res = run(emu, truth_path=args.truth, duration=args.duration, announce=announce,
                  log=lambda m: print(f"bayescal emulate: {m}", file=sys.stderr, flush=True))
    finally:
        if stop_following is not None:
            stop_following.set()
    print(f"bayescal emulate: sent {res['lines']} lines in {res['elapsed']:.1f} s"
          + (f", dropped {res['dropped']} while nobody was reading" if res["dropped"] else ""), file=sys.stderr)
    return 0


def run_send(args) -> int:
    from bayescal.device import motioncal_packet as motioncal
    from bayescal.errors import InputError

    mag, accel = motioncal.load_calibrations(args.calibrations)
    values = motioncal.packet_values(mag, accel, ut_per_unit=args.ut_per_unit, field_ut=args.field_ut,
                                     g_per_unit=args.g_per_unit)
    packet = motioncal.build_packet(values["mag_offset"], values["field"], values["softiron"],
                                    values["accel_offset"], values["gyro_offset"])
    for note in motioncal.plausibility(values) if mag is not None else []:
        print(f"bayescal send: warning: {note}", file=sys.stderr)
    w = values["softiron"]
    print("hard iron (uT): " + ", ".join(f"{v:.3f}" for v in values["mag_offset"])
          + f"; field {values['field']:.3f} uT; soft iron: "
          + "; ".join(", ".join(f"{v:.4f}" for v in row) for row in w)
          + ("; accel offsets (m/s^2): " + ", ".join(f"{v:.4f}" for v in values["accel_offset"]) if accel else ""))
    if args.packet_out:
        from bayescal.files import write_atomic

        write_atomic(args.packet_out, packet)  # a calibration too: never half-written
    if not args.port:
        if args.packet_out:
            return 0
        raise InputError("no --port given", hint="pass --port PORT (or --packet-out FILE to only write the packet)")
    result = motioncal.send(args.port, packet, values, baud=args.baud, wait=args.wait)
    if result == "confirmed":
        print(f"sent {len(packet)} bytes to {args.port}; the sketch confirmed the new calibration")
    else:
        print(f"sent {len(packet)} bytes to {args.port}; no confirmation seen in {args.wait:g} s "
              "(the sketch may not echo Cal1:/Cal2: lines)")
    return 0
