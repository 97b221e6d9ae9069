"""``bayescal fit FILE --sensor imu``: the accelerometer and the gyroscope of one timed session (bayescal.gyro);
``--sensor all``: the magnetometer as well, through the pair fit (bayescal.pair.joint)."""

from __future__ import annotations

import json
import sys


def run_fit_imu(args, posterior_options) -> int:
    from bayescal.cli.pair import print_notes
    from bayescal.cli.startup import fit_imports
    from bayescal.errors import InputError
    from bayescal.readings.formats import read_readings

    unsupported = [f"--{k}" for k in ("robust", "prior") if posterior_options.get(k)]
    if unsupported:
        raise InputError(f"{' and '.join(unsupported)} are not available with --sensor imu",
                         hint="the gyroscope's posterior has its own weak prior and a Gaussian likelihood")
    readings = read_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows)
    want = ("accel", "gyro", "mag") if args.sensor == "all" else ("accel", "gyro")
    missing = [s for s in want if s not in readings.arrays]
    if missing:
        raise InputError(f"no {' or '.join(missing)} columns (found {', '.join(readings.columns)})", path=args.file,
                         hint="name them ax,ay,az, gx,gy,gz" + (", mx,my,mz" if args.sensor == "all" else "")
                              + " (or record Raw: lines), with a time column")
    unit = getattr(args, "gyro_unit", None) or readings.units.get("gyro")
    temperature = None if getattr(args, "no_temperature", False) else readings.temperature
    with fit_imports(args, args.sensor, len(readings.arrays["accel"]), readings) as remember:
        from bayescal.gyro.imu import fit_imu

        if args.sensor == "all" and temperature is not None:
            from bayescal.pair.temperature import fit_pair_with_temperature
        elif args.sensor == "all":
            from bayescal.pair.joint import fit_pair
    cal = fit_imu(readings.arrays["accel"], readings.arrays["gyro"], readings.time, unit=unit,
                  accel_model=args.model, source=args.file, lines=readings.lines, rails=readings.rails("accel"),
                  samples=posterior_options.get("samples"), walkers=posterior_options.get("walkers"),
                  seed=posterior_options.get("seed", 0), chain=posterior_options.get("chain"),
                  temperature=temperature, temperature_model=getattr(args, "temperature", None) or "linear")
    if args.sensor == "all":
        options = dict(static="time", accel_model=args.accel_model, mag_model=args.mag_model, source=args.file,
                       rails={k: readings.rails(k) for k in ("accel", "mag")}, lines=readings.lines)
        if temperature is not None:
            cal.pair = fit_pair_with_temperature(readings.arrays["accel"], readings.arrays["mag"], temperature,
                                                 readings.time, temperature_model=getattr(args, "temperature", None)
                                                 or "linear", **options)
        else:
            cal.pair = fit_pair(readings.arrays["accel"], readings.arrays["mag"], readings.time, **options)
    remember()
    refused = not cal.converged or cal.accel.quality.get("verdict") == "redo" or (
        cal.pair is not None and not cal.pair.converged)
    notes = [] if unit else [f"gyro rates taken as {cal.gyro.unit} (from their size); --gyro-unit sets it"]
    for section in (cal.accel.temperature, cal.gyro.temperature):
        notes += list((section or {}).get("undetermined", []))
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
        reasons = cal.accel.quality.get("reasons") or [
            "the magnetometer's pair fit did not converge" if cal.pair is not None and not cal.pair.converged
            else "the gyroscope fit did not converge"]
        print(f"bayescal fit: error: {args.file}: no calibration ({'; '.join(reasons)})"
              + (f"; nothing written to {args.out}" if args.out else ""), file=sys.stderr)
        return 1
    return 0


def run_apply_imu(args, cal) -> int:
    """``bayescal apply IMU.json FILE``: calibrated ``ax,ay,az,gx,gy,gz`` (and ``mx,my,mz`` in the accelerometer's
    frame for a ``--sensor all`` calibration) as CSV."""
    import numpy as np

    from bayescal.cli.temperature import TemperatureColumn
    from bayescal.files import write_output
    from bayescal.readings.formats import iter_readings

    mag = cal.pair is not None
    temperature_of = TemperatureColumn(cal, "apply", args.file)

    def chunks():
        yield "ax,ay,az,gx,gy,gz" + (",mx,my,mz" if mag else "") + "\n"
        for part in iter_readings(args.file, columns=args.columns, skip_bad_rows=args.skip_bad_rows):
            out = cal.apply(part.data("accel"), part.data("gyro"), part.data("mag") if mag else None,
                            temperature=temperature_of(part.temperature, part.units))
            rows = np.hstack(out)
            fmt = ",".join(["%.9g"] * rows.shape[1]) + "\n"
            yield "".join(fmt % tuple(r) for r in rows.tolist())

    write_output(args.out, chunks())
    return 0
