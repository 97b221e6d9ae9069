"""``bayescal fit``, ``bayescal apply`` and ``bayescal simulate``."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("fit", help="calibrate a sensor from a file of raw readings",
                       description="Fit offset, scale and misalignment (c = A (r - b)) to a file of raw readings.")
    p.add_argument("file", help="CSV with a header, headerless numeric columns, or MotionCal Raw: lines")
    p.add_argument("--sensor", default=None,
                   help="accel or mag (default: from the column names, else accel)")
    p.add_argument("--model", default=None,
                   help="gauge: triangular (accel default), symmetric (mag default) or diagonal (the paper's model)")
    p.add_argument("--field", type=float, default=None, help="magnitude of the reference field (default 1: g or normalised)")
    p.add_argument("--columns", default=None, help="three columns to use: indices from 0 (0,1,2) or names (mx,my,mz)")
    p.add_argument("--skip-bad-rows", action="store_true", help="skip and count rows that cannot be parsed")
    p.add_argument("--out", default=None, help="write the calibration JSON here (atomically)")
    p.add_argument("--json", action="store_true", help="print the calibration JSON to stdout instead of the table")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="also write a summary figure (clouds before/after, residual histogram) as a PNG")
    p.set_defaults(func=run_fit)

    a = sub.add_parser("apply", help="write calibrated readings as CSV",
                       description="Apply a calibration file to raw readings; writes CSV (stdout or --out).")
    a.add_argument("calibration", help="calibration JSON from 'bayescal fit --out'")
    a.add_argument("file", help="raw readings, in any format 'fit' reads")
    a.add_argument("--columns", default=None, help="three columns to use (as for fit)")
    a.add_argument("--skip-bad-rows", action="store_true")
    a.add_argument("--out", default=None, help="output CSV (default: stdout)")
    a.set_defaults(func=run_apply)

    s = sub.add_parser("simulate", help="write a simulated session with known truth",
                       description="Simulate a session; the truth goes beside it as NAME.truth.json.")
    s.add_argument("--sensor", default="accel", help="accel or mag")
    s.add_argument("--n", type=int, default=2000, help="number of readings")
    s.add_argument("--noise", type=float, default=0.01, help="noise sd as a fraction of the field")
    s.add_argument("--coverage", default="full", help="full, band or cap")
    s.add_argument("--model", default=None, help="gauge of the simulated distortion")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True, help="output CSV")
    s.set_defaults(func=run_simulate)


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second ``bayescal fit`` skips compiling."""
    import jax

    folder = os.environ.get("BAYESCAL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "bayescal", "jax")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return  # no cache: slower, not wrong
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def _check_choice(value, choices, flag):
    from .errors import InputError

    if value is not None and value not in choices:
        raise InputError(f"unknown {flag} {value!r}", hint=f"choose one of {', '.join(choices)}")


def load_session(args, sensor=None):
    """Read ``args.file`` and return ``(readings, array, sensor)``."""
    from .io import read_readings

    readings = read_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows)
    sensor = sensor or readings.guess_sensor() or "accel"
    return readings, readings.data(sensor), sensor


def run_fit(args) -> int:
    from . import model as _model
    from .fitting import SENSORS

    _check_choice(args.sensor, SENSORS, "--sensor")
    _check_choice(args.model, _model.GAUGES, "--model")
    readings, data, sensor = load_session(args, args.sensor)
    enable_compilation_cache()
    from .fitting import fit

    cal = fit(data, sensor=sensor, model=args.model, field=args.field, source=args.file)
    if readings.skipped:
        cal.quality["skipped_rows"] = readings.skipped
    if args.out:
        cal.save(args.out)
    if args.plot:
        from .plots import summary_figure

        summary_figure(data, cal, source=Path(args.file).name, path=args.plot)
    if args.json:
        print(json.dumps(cal.to_json(), indent=2))
    else:
        print(f"{args.file}: {readings.n} readings" + (f" ({readings.skipped} bad rows skipped)" if readings.skipped else ""))
        print(cal.summary())
        if args.out:
            print(f"calibration written to {args.out}")
        if args.plot:
            print(f"figure written to {args.plot}")
    if not cal.converged:
        print(f"bayescal fit: error: {args.file}: the fit did not converge"
              + (f" ({', '.join(cal.undetermined)} undetermined)" if cal.undetermined else "")
              + "; record more orientations", file=sys.stderr)
        return 1
    if cal.undetermined:
        from .quality import advice

        print(f"bayescal fit: warning: {args.file}: {advice(cal.undetermined)}", file=sys.stderr)
    return 0


def run_apply(args) -> int:
    from .calibration import Calibration, write_atomic

    cal = Calibration.load(args.calibration)
    _, data, _ = load_session(args, cal.sensor or None)
    out = cal.apply(data)
    p = "a" if cal.sensor == "accel" else "m" if cal.sensor == "mag" else ""
    header = ",".join(p + ax for ax in "xyz")
    lines = [header] + [",".join(f"{v:.9g}" for v in row) for row in out]
    text = "\n".join(lines) + "\n"
    if args.out:
        write_atomic(Path(args.out), text)
    else:
        sys.stdout.write(text)
    return 0


def run_simulate(args) -> int:
    from .errors import InputError
    from .simulate import COVERAGES, SENSORS, simulate

    _check_choice(args.sensor, SENSORS, "--sensor")
    _check_choice(args.coverage, COVERAGES, "--coverage")
    if args.n < 1:
        raise InputError("--n must be at least 1")
    session = simulate(args.sensor, n=args.n, noise=args.noise, coverage=args.coverage, model=args.model, seed=args.seed)
    if not Path(args.out).parent.is_dir():
        raise InputError("the output folder does not exist", path=args.out)
    session.to_csv(args.out)
    print(f"wrote {args.n} {args.sensor} readings to {args.out} (truth in {Path(args.out).with_suffix('.truth.json')})")
    return 0
