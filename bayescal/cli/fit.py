"""``bayescal fit``, ``bayescal apply`` and ``bayescal simulate``."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("fit", help="calibrate a sensor from a file of raw readings",
                       description="Fit offset, scale and misalignment (c = A (r - b)) to a file of raw readings.")
    p.add_argument("file", help="CSV with a header, headerless numeric columns, or MotionCal Raw: lines")
    p.add_argument("--sensor", default=None,
                   help="accel, mag, both (paired ax..az,mx..mz: the two calibrations and their alignment), or imu "
                        "(accelerometer + gyroscope of a timed session with pauses: docs/gyro.md), or all (imu, and the "
                        "magnetometer through the pair fit); "
                        "default: from the column names (both when the file has both; docs/columns.md), else from "
                        "the readings' size (1 g or 9.8 m/s^2: accel; 20-70 uT or 0.2-0.7 G: mag), said in a note")
    p.add_argument("--model", default=None,
                   help="gauge: triangular (accel default), symmetric (mag default) or diagonal (the paper's model)")
    p.add_argument("--field", type=float, default=None, help="magnitude of the reference field (default 1: g or normalised)")
    p.add_argument("--columns", default=None, help="three columns to use: indices from 0 (0,1,2) or names (mx,my,mz)")
    p.add_argument("--skip-bad-rows", action="store_true", help="skip and count rows that cannot be parsed")
    p.add_argument("--out", default=None, help="write the calibration JSON here (atomically)")
    p.add_argument("--json", action="store_true", help="print the calibration JSON to stdout instead of the table")
    p.add_argument("--residual", default="geometric", choices=("geometric", "radial"),
                   help="geometric (default): the posterior mode of each reading's distance to the ellipsoid, "
                        "honest on partial coverage; radial: least squares of |A(r-b)|-F, the paper's comparison")
    p.add_argument("--temperature", choices=("linear", "quadratic"), default="linear",
                   help="with a temperature column (temp, temp_c, T, die_temp...): offsets b0 + s (T - T0), or with "
                        "a second-order term; the file says whether the drift is significant (docs/temperature.md)")
    p.add_argument("--no-temperature", action="store_true", help="ignore the file's temperature column")
    p.add_argument("--gyro-unit", choices=("deg/s", "rad/s"), default=None,
                   help="with --sensor imu: the unit of the raw rates (default: the file's, else from their size)")
    p.add_argument("--plot", default=None, metavar="PNG",
                   help="also write a summary figure (clouds before/after, residual histogram) as a PNG")
    from bayescal.cli.pair import add_fit_arguments

    add_fit_arguments(p)  # --lat/--lon/--alt/--date, --static, --accel-model/--mag-model
    from bayescal.cli.posterior_options import add_arguments as add_posterior_arguments

    add_posterior_arguments(p)  # --samples, --walkers, --robust, --prior, --chain, --seed, --quiet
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
    s.add_argument("--sensor", default="accel",
                   help="accel, mag, both (a board's paired ax..az,mx..mz; the magnetometer 3° off the accelerometer, "
                        "dip 60°), imu (t,ax..az,gx..gz: 50 s still, then --motions hand motions between pauses), or "
                        "all (imu with mx..mz: the magnetometer 3° off the accelerometer, dip 60°)")
    s.add_argument("--warm-up", default=None, metavar="FROM:TO",
                   help="with --sensor accel, mag, both, imu or all: a temperature column (temp_c) rising from FROM "
                        "to TO °C, the offsets following it by --temp-slope (and the gyro bias by --gyro-temp-slope)")
    s.add_argument("--temp-slope", type=float, default=0.002,
                   help="with --warm-up: offset drift per °C as a fraction of the field (0 for a drift-free twin)")
    s.add_argument("--gyro-temp-slope", type=float, default=None, metavar="DPS",
                   help="with --warm-up and --sensor imu or all: gyro bias drift in °/s per °C (default 0.02; 0 for "
                        "a drift-free twin)")
    s.add_argument("--motions", type=int, default=36, help="with --sensor imu: motions between static poses")
    s.add_argument("--axes", default="xyz",
                   help="with --sensor imu: the body axes the motions turn about, e.g. xy (z is then not excited)")
    s.add_argument("--pauses", type=int, default=None,
                   help="with --sensor both: a timed session (t column) of this many static pauses with motion between")
    s.add_argument("--n", type=int, default=2000, help="number of readings")
    s.add_argument("--noise", type=float, default=0.01, help="noise sd as a fraction of the field")
    s.add_argument("--coverage", default="full",
                   help="which directions the readings cover: full (the whole sphere: a board turned every way), "
                        "band (a board kept level, turned in heading and tilted up to 15 degrees), cap (the "
                        "directions within 60 degrees of one axis: a board that cannot be turned over)")
    s.add_argument("--model", default=None,
                   help="gauge of the simulated distortion (default: triangular for accel, symmetric for mag)")
    s.add_argument("--seed", type=int, default=0, help="random seed")
    s.add_argument("--out", required=True, help="output CSV")
    s.set_defaults(func=run_simulate)


def _check_choice(value, choices, flag):
    from bayescal.errors import InputError

    if value is not None and value not in choices:
        raise InputError(f"unknown {flag} {value!r}", hint=f"choose one of {', '.join(choices)}")


def load_session(args, sensor=None):
    """Read ``args.file`` and return ``(readings, sensor, notes)``: without ``--sensor``, the sensor the
    file holds (:mod:`bayescal.readings.infer`); ``notes`` say what was assumed, with the flag that
    changes it, and what was passed over (printed once the fit has run: an error stays one line)."""
    from bayescal.readings.formats import read_readings
    from bayescal.readings.infer import infer_sensor

    readings = read_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows)
    notes = []
    if readings.ignored:
        notes.append(f"{readings.ignored} lines that are not readings (Uni:, Cal1:, Cal2: …) passed over")
    if sensor is None:
        sensor, why = infer_sensor(readings)
        if sensor == "both" and (args.model is not None or args.field is not None):
            from bayescal.errors import InputError

            raise InputError("the file holds accelerometer and magnetometer readings, and --model/--field set one "
                             "sensor's", path=args.file, hint="pass --sensor accel or --sensor mag")
        if sensor == "both":
            sensor, why = _calibratable(readings, why)
        notes.append(why)
    return readings, sensor, notes


def _calibratable(readings, why):
    """Both sensors in the file: together, unless one of them cannot be calibrated (stuck, still, flat);
    then the other alone, and the reason."""
    from bayescal.errors import InputError
    from bayescal.fitting.sensor import check_structure
    from bayescal.readings.clean import check_readings

    reasons = {}
    for name in ("accel", "mag"):
        try:
            check_structure(check_readings(readings.arrays[name]))
        except InputError as e:
            reasons[name] = e.what
    if len(reasons) == 1:
        bad = next(iter(reasons))
        good = "mag" if bad == "accel" else "accel"
        word = {"accel": "accelerometer", "mag": "magnetometer"}
        return good, (f"accelerometer and magnetometer columns, but the {word[bad]} cannot be calibrated "
                      f"({reasons[bad]}): calibrating the {word[good]} alone; pass --sensor to choose")
    return "both", why


def run_fit(args) -> int:
    from bayescal import model as _model
    from bayescal.files import check_output
    from bayescal.vocabulary import SENSORS

    for out in (args.out, getattr(args, "plot", None)):  # fail before the fit, not after it
        if out:
            check_output(out, inputs=[args.file])
    from bayescal.cli.posterior_options import options_from_args

    posterior_options = options_from_args(args)  # checks --prior and --chain before the fit
    _check_choice(args.sensor, SENSORS + ("both", "imu", "all"), "--sensor")
    _check_choice(args.model, _model.GAUGES, "--model")
    if args.sensor in ("imu", "all"):
        from bayescal.cli.imu import run_fit_imu

        return run_fit_imu(args, posterior_options)
    if args.sensor == "both":
        from bayescal.cli.pair import run_fit_both

        return run_fit_both(args, posterior_options)
    readings, sensor, assumed = load_session(args, args.sensor)
    if sensor == "both":
        from bayescal.cli.pair import run_fit_both

        return run_fit_both(args, posterior_options, readings, assumed)
    data = readings.data(sensor)
    from bayescal.cli.pair import location_of
    from bayescal.cli.startup import fit_imports

    location = location_of(args)
    with fit_imports(args, sensor, len(data), readings) as remember:
        from bayescal.fitting.sensor import fit

    if posterior_options and args.residual == "radial":
        from bayescal.errors import InputError

        raise InputError("--samples samples the geometric likelihood; --residual radial is the point fit only",
                         hint="drop --residual radial, or drop --samples")
    options = dict(sensor=sensor, model=args.model, field=args.field, source=args.file, lines=readings.lines,
                   residual=args.residual, t=readings.time, static=getattr(args, "static", None) or "auto",
                   location=location, **posterior_options)
    if readings.temperature is not None and not args.no_temperature:  # offset slopes, and whether they are real
        from bayescal.fitting.entry import fit_with_temperature

        cal = fit_with_temperature(data, readings.temperature, temperature_model=args.temperature,
                                   rails=readings.rails(sensor),
                                   **options)
        for reason in cal.temperature["undetermined"]:
            assumed.append(reason)
    else:
        cal = fit(data, rails=readings.rails(sensor), **options)
    remember()
    if readings.skipped:
        cal.quality["skipped_rows"] = readings.skipped
    refused = cal.quality.get("verdict") == "redo" or not cal.converged
    if not refused:  # an error (raised, or a refusal) stays one line
        from bayescal.cli.pair import print_notes

        print_notes(args, assumed)
    written = bool(args.out) and not refused  # never a calibration that cannot be trusted
    if written:
        cal.save(args.out)
    if args.plot:
        from bayescal.plots import summary_figure
        from bayescal.readings.static import pose_means

        rows = pose_means(data, cal.static["intervals"]) if cal.static and "intervals" in cal.static else data
        summary_figure(rows, cal, source=Path(args.file).name, path=args.plot)
    if args.json and not refused:
        print(json.dumps(cal.to_json(), indent=2))
    elif not args.json:
        print(cal.summary())
        print(f"{args.file}: {readings.n} readings" + (f" ({readings.skipped} bad rows skipped)" if readings.skipped else ""))
        if written:
            print(f"calibration written to {args.out}")
        if args.plot:
            print(f"figure written to {args.plot}")
    from bayescal.readings.clean import notes

    for note in notes(cal.quality, cal.n, warnings_only=True):
        print(f"bayescal fit: warning: {args.file}: {note}", file=sys.stderr)
    if (cal.static or {}).get("mode") == "low-motion":
        print(f"bayescal fit: warning: {args.file}: {cal.static['warning']}", file=sys.stderr)
    if refused:
        from bayescal.report import advice

        reasons = cal.quality.get("reasons") or ["the fit did not converge"]
        hint = advice(cal.undetermined, cal.quality.get("held_by_prior", []), cal.quality.get("coverage")) or \
            "record more orientations"
        print(f"bayescal fit: error: {args.file}: no calibration ({'; '.join(reasons)})"
              + (f"; nothing written to {args.out}" if args.out else "") + f"; {hint}", file=sys.stderr)
        return 1
    if cal.undetermined or cal.quality.get("held_by_prior"):
        from bayescal.report import advice

        print(f"bayescal fit: warning: {args.file}: "
              f"{advice(cal.undetermined, cal.quality.get('held_by_prior', []), cal.quality.get('coverage'))}",
              file=sys.stderr)
    return 0


def run_apply(args) -> int:
    from bayescal.calibration import load
    from bayescal.files import check_output, write_output

    if args.out:
        check_output(args.out, inputs=[args.file, args.calibration])
    cal = load(args.calibration)
    if cal.kind == "pair":  # accelerometer + magnetometer: both, in the accelerometer frame
        from bayescal.cli.pair import run_apply_both

        return run_apply_both(args, cal)
    if cal.kind == "imu":  # accelerometer + gyroscope
        from bayescal.cli.imu import run_apply_imu

        return run_apply_imu(args, cal)
    p = "a" if cal.sensor == "accel" else "m" if cal.sensor == "mag" else ""
    header = ",".join(p + ax for ax in "xyz")
    from bayescal.cli.temperature import TemperatureColumn

    temperature_of = TemperatureColumn(cal, "apply", args.file)

    def chunks():  # block by block: memory stays bounded whatever the length of the file
        from bayescal.readings.formats import iter_readings

        yield header + "\n"
        for part in iter_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows):
            temp = temperature_of(part.temperature, part.units)
            out = cal.apply(part.data(cal.sensor or part.guess_sensor() or "accel"), temperature=temp)
            yield "".join(["%.9g,%.9g,%.9g\n" % row for row in map(tuple, out.tolist())])

    write_output(args.out, chunks())  # to --out: a temporary file, renamed when complete
    return 0


def run_simulate(args) -> int:
    from bayescal import model as _model
    from bayescal.errors import InputError
    from bayescal.files import check_output
    from bayescal.readings.formats import MAX_ROWS
    from bayescal.sim.sensor import COVERAGES, simulate
    from bayescal.vocabulary import SENSORS

    _check_choice(args.sensor, SENSORS + ("both", "imu", "all"), "--sensor")
    _check_choice(args.coverage, COVERAGES, "--coverage")
    _check_choice(args.model, _model.GAUGES, "--model")
    if args.pauses is not None and (args.sensor != "both" or args.pauses < 9):
        raise InputError("--pauses needs --sensor both and at least 9 pauses", hint="e.g. --sensor both --pauses 24")
    if not 1 <= args.n <= MAX_ROWS:
        raise InputError(f"--n must be at least 1 and at most {MAX_ROWS:,}, not {args.n}", hint="e.g. --n 2000")
    if not (args.noise >= 0 and args.noise < 1):  # also refuses nan
        raise InputError(f"--noise is a fraction of the field, from 0 to below 1, not {args.noise}", hint="e.g. --noise 0.01")
    if args.seed < 0:
        raise InputError(f"--seed must be 0 or more, not {args.seed}", hint="e.g. --seed 1")
    check_output(args.out)
    warm_up = _warm_up(args)
    if args.sensor in ("imu", "all"):
        return _simulate_imu(args, warm_up)
    if args.sensor == "both":
        from bayescal.sim.pair import simulate_pair

        session = simulate_pair(n=args.n, seed=args.seed, pauses=args.pauses)
        if warm_up is not None:
            from bayescal.sim.temperature import warm_pair

            session = warm_pair(session, *warm_up, args.temp_slope, seed=args.seed)
    else:
        session = simulate(args.sensor, n=args.n, noise=args.noise, coverage=args.coverage, model=args.model, seed=args.seed)
        if warm_up is not None:
            from bayescal.sim.temperature import warm

            session = warm(session, *warm_up, args.temp_slope, seed=args.seed)
    if not Path(args.out).parent.is_dir():
        raise InputError("the output folder does not exist", path=args.out)
    session.to_csv(args.out)
    n = len(session.temperature) if warm_up else len(session.table() if args.sensor == "both" else session.readings)
    print(f"wrote {n} {args.sensor} readings"
          + (f" warming {args.warm_up} °C" if args.warm_up else "") + " to "
          f"{args.out} (truth in {Path(args.out).with_suffix('.truth.json')})")
    return 0


def _warm_up(args):
    """``(from_c, to_c)`` of ``--warm-up FROM:TO``, or None; refuses what it cannot simulate."""
    from bayescal.errors import InputError

    if args.warm_up is None:
        if args.gyro_temp_slope is not None:
            raise InputError("--gyro-temp-slope needs --warm-up FROM:TO", hint="e.g. --warm-up 20:45")
        return None
    if args.gyro_temp_slope is not None and args.sensor not in ("imu", "all"):
        raise InputError("--gyro-temp-slope needs --sensor imu or all", hint="drop it, or pass --sensor imu")
    try:
        lo, hi = (float(v) for v in args.warm_up.split(":"))
    except ValueError:
        raise InputError(f"--warm-up FROM:TO in °C, not {args.warm_up!r}", hint="e.g. --warm-up 20:45") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InputError(f"--warm-up FROM:TO takes two numbers of °C, not {args.warm_up!r}",
                         hint="e.g. --warm-up 20:45")
    return lo, hi


def _simulate_imu(args, warm_up=None) -> int:
    from bayescal.errors import InputError
    from bayescal.sim.imu import simulate_imu

    axes = tuple(args.axes)
    if not 2 <= args.motions <= 1000 or not set(axes) <= set("xyz") or not axes:
        raise InputError("--motions takes 2 to 1000 and --axes letters of xyz", hint="e.g. --motions 36 --axes xy")
    if not Path(args.out).parent.is_dir():
        raise InputError("the output folder does not exist", path=args.out)
    session = simulate_imu(motions=args.motions, axes=axes, seed=args.seed, magnetometer=args.sensor == "all")
    n = len(session.t)
    if warm_up is not None:
        from bayescal.sim.temperature import GYRO_SLOPE_DPS, warm_imu

        gyro_slope = GYRO_SLOPE_DPS if args.gyro_temp_slope is None else args.gyro_temp_slope
        session = warm_imu(session, *warm_up, args.temp_slope, gyro_slope, seed=args.seed)
    session.to_csv(args.out)
    print(f"wrote {n} imu readings ({args.motions} motions)" + (f" warming {args.warm_up} °C" if warm_up else "")
          + f" to {args.out} "
          f"(truth in {Path(args.out).with_suffix('.truth.json')})")
    return 0
