"""``bayescal fit FILE --sensor imu``: the accelerometer and the gyroscope of one timed session (bayescal.gyro)."""

from __future__ import annotations

import json
import sys


def run_fit_imu(args, posterior_options) -> int:
    from bayescal import runtime
    from bayescal.cli.pair import print_notes
    from bayescal.errors import InputError
    from bayescal.gyro.imu import fit_imu
    from bayescal.readings.formats import read_readings

    unsupported = [f"--{k}" for k in ("robust", "prior") if posterior_options.get(k)]
    if unsupported:
        raise InputError(f"{' and '.join(unsupported)} are not available with --sensor imu",
                         hint="the gyroscope's posterior has its own weak prior and a Gaussian likelihood")
    readings = read_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows)
    missing = [s for s in ("accel", "gyro") if s not in readings.arrays]
    if missing:
        raise InputError(f"no {' or '.join(missing)} columns (found {', '.join(readings.columns)})", path=args.file,
                         hint="name them ax,ay,az and gx,gy,gz (or record Raw: lines), with a time column")
    runtime.enable_compilation_cache()
    unit = getattr(args, "gyro_unit", None) or readings.units.get("gyro")
    cal = fit_imu(readings.arrays["accel"], readings.arrays["gyro"], readings.time, unit=unit,
                  accel_model=args.model, source=args.file, lines=readings.lines, rails=readings.rails("accel"),
                  samples=posterior_options.get("samples"), walkers=posterior_options.get("walkers"),
                  seed=posterior_options.get("seed", 0), chain=posterior_options.get("chain"))
    refused = not cal.converged or cal.accel.quality.get("verdict") == "redo"
    notes = [] if unit else [f"gyro rates taken as {cal.gyro.unit} (from their size); --gyro-unit sets it"]
    if not refused:
        print_notes(args, notes)
    written = bool(args.out) and not refused
    if written:
        cal.save(args.out)
    if args.json and not refused:
        print(json.dumps(cal.to_json(), indent=2))
    elif not args.json:
        print(cal.summary())
        print(f"{args.file}: {readings.n} readings")
        if written:
            print(f"calibration written to {args.out}")
    for reason in cal.gyro.undetermined:
        print(f"bayescal fit: warning: {args.file}: {reason}", file=sys.stderr)
    for o in cal.gyro.quality.get("left_out", []):
        print(f"bayescal fit: warning: {args.file}: the motion of rows {o['rows'][0] + 1}-{o['rows'][1] + 1} left "
              f"out of the gyroscope fit (gravity missed by {o['miss_deg']:.2f}°)", file=sys.stderr)
    if refused:
        reasons = cal.accel.quality.get("reasons") or ["the gyroscope fit did not converge"]
        print(f"bayescal fit: error: {args.file}: no calibration ({'; '.join(reasons)})"
              + (f"; nothing written to {args.out}" if args.out else ""), file=sys.stderr)
        return 1
    return 0


def run_apply_imu(args, cal) -> int:
    """``bayescal apply IMU.json FILE``: calibrated ``ax,ay,az,gx,gy,gz`` as CSV."""
    from bayescal.files import write_output
    from bayescal.readings.formats import iter_readings

    def chunks():
        yield "ax,ay,az,gx,gy,gz\n"
        for part in iter_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows):
            a, g = cal.apply(part.data("accel"), part.data("gyro"))
            yield "".join("%.9g,%.9g,%.9g,%.9g,%.9g,%.9g\n" % row for row in map(tuple, (a.tolist() and
                          [(*x, *y) for x, y in zip(a.tolist(), g.tolist())])))

    write_output(args.out, chunks())
    return 0
