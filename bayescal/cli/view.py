"""``bayescal view FILE`` and the ``--view`` of ``bayescal record``: the live page (bayescal.live)."""

from __future__ import annotations

import sys

from bayescal.vocabulary import VIEW_HOST as DEFAULT_HOST  # not the server: building the parser stays light
from bayescal.vocabulary import VIEW_PORT as DEFAULT_PORT


def add_view_options(p) -> None:
    """``--view-port``, ``--view-host`` and ``--open`` (``record`` adds ``--view`` itself)."""
    p.add_argument("--view-port", type=int, default=DEFAULT_PORT, metavar="P",
                   help="port of the live page (0 picks a free one)")
    p.add_argument("--view-host", default=DEFAULT_HOST, metavar="HOST",
                   help="address the page is served on (only this machine by default; 0.0.0.0 lets others in)")
    p.add_argument("--open", action="store_true", help="open the page in the default browser")


def register(sub) -> None:
    p = sub.add_parser("view", help="replay a recorded session through the live page",
                       description="Serve the live page (the sphere filling, the live fit with its standard "
                                   "errors, the verdict and the next orientation to record) for a recorded file, "
                                   "replayed at the pace it was recorded. Stop with Ctrl-C.")
    p.add_argument("file", help="a session file (bayescal record's CSV, a CSV log, or Raw: lines)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="replay speed: 2 is twice as fast, 0 shows every row at once")
    p.add_argument("--rate", type=float, default=100.0, metavar="HZ",
                   help="rows per second when the file has no time column")
    p.add_argument("--columns", help="column names for a headerless file, e.g. ax,ay,az,mx,my,mz")
    p.add_argument("--exit", action="store_true", help="stop serving once the replay has ended and been fitted")
    add_view_options(p)
    p.set_defaults(func=run_view)


def start_view(session, args, title: str):
    """Serve ``session``'s page; prints where on stderr."""
    from bayescal.live.server import ViewServer

    server = ViewServer(session, port=args.view_port, host=args.view_host, title=title).start()
    print(f"bayescal {args.command}: live view at {server.url}", file=sys.stderr, flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(server.url)
    return server


def run_view(args) -> int:
    import threading
    import time

    from bayescal.errors import InputError
    from bayescal.live.replay import replay
    from bayescal.live.session import LiveSession
    from bayescal.readings.formats import read_readings
    from bayescal.runtime import enable_compilation_cache

    if not args.speed >= 0 or not args.rate > 0:
        raise InputError("--speed must be 0 or more and --rate positive")
    columns = [c.strip() for c in args.columns.split(",") if c.strip()] if args.columns else None
    readings = read_readings(args.file, columns=columns)
    if not set(readings.arrays) & {"accel", "mag", "xyz"}:
        raise InputError(f"no accelerometer or magnetometer columns (found {', '.join(readings.columns)})",
                         path=args.file, hint="name them ax,ay,az / mx,my,mz or pass --columns")
    enable_compilation_cache()
    session = LiveSession().start()
    server = start_view(session, args, title=args.file)
    stop = threading.Event()
    try:
        fed = replay(readings, session, speed=args.speed, rate=args.rate, stop=stop)
        print(f"bayescal view: replayed {fed} rows; serving until Ctrl-C", file=sys.stderr, flush=True)
        while not session.caught_up() and session.error is None:
            time.sleep(0.1)
        while not args.exit:
            time.sleep(0.5)
    except KeyboardInterrupt:
        stop.set()
    finally:
        session.stop()
        server.stop()
    return 0
