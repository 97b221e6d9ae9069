"""``bayescal fit --sensor both``, field references (``--lat/--lon/--alt/--date``), ``--static``, ``bayescal heading``.

The ``fit`` parser itself lives in :mod:`bayescal.cli.fit`; it calls
:func:`add_fit_arguments` for the options here and hands ``--sensor both`` to
:func:`run_fit_both`. Nothing heavy is imported at module level.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_fit_arguments(p) -> None:
    """The joint-fit, reference and static options of ``bayescal fit``."""
    g = p.add_argument_group(
        "location (World Magnetic Model field and WGS-84 gravity)",
        "With --lat and --lon the magnetometer is calibrated in µT to the model's field strength and the "
        "accelerometer in m/s² to normal gravity; the model's inclination is compared with the estimated dip "
        "and its declination turns headings to true north.",
    )
    g.add_argument("--lat", type=float, default=None, metavar="DEG", help="geodetic latitude, degrees north")
    g.add_argument("--lon", type=float, default=None, metavar="DEG", help="longitude, degrees east")
    g.add_argument("--alt", type=float, default=0.0, metavar="METRES",
                   help="height above the WGS-84 ellipsoid (or sea level) in METRES, not km (default 0)")
    g.add_argument("--date", default=None, metavar="YYYY-MM-DD",
                   help="date of the recording, picks the model edition (default today)")
    j = p.add_argument_group("static poses (accelerometer) and --sensor both")
    j.add_argument("--static", default="auto", metavar="MODE",
                   help="which accelerometer rows are static poses: auto (time if the file has a time column, "
                        "else all; a timed recording without enough pauses uses its calmer half, with a warning), "
                        "all (every row is a pose), rows (detect pauses by row index), "
                        "time (detect pauses with the time column; too few is an error)")
    j.add_argument("--accel-model", default=None, help="gauge for the accelerometer with --sensor both (default triangular)")
    j.add_argument("--mag-model", default=None, help="gauge for the magnetometer with --sensor both (default symmetric)")


def location_of(args) -> dict | None:
    from bayescal.errors import InputError

    lat, lon = getattr(args, "lat", None), getattr(args, "lon", None)
    if lat is None and lon is None:
        if getattr(args, "date", None) is not None:
            raise InputError("--date needs a location", hint="pass --lat and --lon too")
        return None
    if lat is None or lon is None:
        raise InputError("a location needs both --lat and --lon")
    return {"lat": lat, "lon": lon, "alt_m": getattr(args, "alt", 0.0) or 0.0, "date": getattr(args, "date", None)}


def print_notes(args, notes) -> None:
    """What was assumed or passed over (``load_session``), one ``note:`` line each on stderr."""
    for note in notes:
        print(f"bayescal {args.command}: note: {args.file}: {note}", file=sys.stderr)


def _check_static(args):
    from bayescal.errors import InputError
    from bayescal.vocabulary import STATIC_MODES

    mode = getattr(args, "static", "auto") or "auto"
    if mode not in STATIC_MODES:
        raise InputError(f"unknown --static {mode!r}", hint=f"choose one of {', '.join(STATIC_MODES)}")
    return mode


def run_fit_both(args, posterior_options=None, readings=None, assumed=()) -> int:
    """``bayescal fit FILE --sensor both`` (with ``--samples N``: the joint posterior, :mod:`bayescal.pair.posterior`).

    When a sensor's fit ran off, the alignment is undetermined and no posterior is sampled: the
    least-squares report is printed, then one error line, exit code 1 (as without ``--samples``).
    """
    from bayescal.cli.startup import fit_imports
    from bayescal.errors import InputError
    from bayescal.readings.formats import read_readings

    if args.columns is not None:
        raise InputError("--columns picks one sensor's three columns; --sensor both reads ax..az and mx..mz",
                         hint="name the columns ax,ay,az,mx,my,mz in the header")
    if args.model is not None:
        raise InputError("--model sets one sensor's gauge", hint="with --sensor both use --accel-model and --mag-model")
    if args.field is not None:
        raise InputError("--field sets one sensor's field", hint="with --sensor both give a location (--lat/--lon) instead")
    mode = _check_static(args)
    if readings is None:
        readings = read_readings(args.file, skip_bad_rows=args.skip_bad_rows)
    if not {"accel", "mag"} <= set(readings.arrays):
        raise InputError(f"--sensor both needs accelerometer and magnetometer columns (found {', '.join(readings.columns)})",
                         path=args.file, hint="a CSV header ax,ay,az,mx,my,mz (optionally t), or MotionCal Raw: lines")
    temperature = readings.temperature is not None and not getattr(args, "no_temperature", False)
    with fit_imports(args, "both", len(readings.arrays["accel"]), readings) as remember:
        if temperature:
            from bayescal.pair.temperature import fit_pair_with_temperature
        else:
            from bayescal.pair.joint import fit_pair
    options = dict(static=mode, accel_model=args.accel_model, mag_model=args.mag_model, location=location_of(args),
                   source=args.file, rails={k: readings.rails(k) for k in ("accel", "mag")}, lines=readings.lines)
    if temperature:
        cal = fit_pair_with_temperature(readings.arrays["accel"], readings.arrays["mag"], readings.temperature,
                                        readings.time, temperature_model=getattr(args, "temperature", None) or "linear",
                                        **options)
        assumed = list(assumed) + [f"{name}: {u}" for name, c in (("accel", cal.accel), ("mag", cal.mag))
                                   for u in c.temperature["undetermined"]]
    else:
        cal = fit_pair(readings.arrays["accel"], readings.arrays["mag"], readings.time, **options)
    remember()
    from bayescal.readings.clean import notes

    acc, mag = cal.accel, cal.mag
    converged = cal.converged
    if converged:  # an error (raised, or a refusal) stays one line
        print_notes(args, assumed)
    if posterior_options and converged:
        from bayescal.errors import NotConverged
        from bayescal.pair.posterior import sample_pair

        try:
            sample_pair(cal, **posterior_options)
        except NotConverged as e:  # a degenerate posterior (joint_posterior.check_not_degenerate): name the file
            raise NotConverged(f"{args.file}: {e}; no calibration written") from None
    if readings.skipped:
        for c in (acc, mag):
            c.quality["skipped_rows"] = readings.skipped
    written = bool(args.out) and converged  # never a calibration that ran off
    if written:
        cal.save(args.out)
    if args.plot:
        from bayescal.plots import pair_summary_figure

        rows = cal.fit_rows or {}  # the rows each sensor was fitted to (static poses, no rails)
        pair_summary_figure(rows.get("accel", readings.arrays["accel"]), rows.get("mag", readings.arrays["mag"]), cal,
                            source=Path(args.file).name, path=args.plot, title=_undetermined_title(cal, args.file))
    if args.json:
        print(json.dumps(cal.to_json(), indent=2))
    else:
        print(f"{args.file}: {readings.n} paired readings" + (f" ({readings.skipped} bad rows skipped)" if readings.skipped else ""))
        print(cal.summary())
        if written:
            print(f"calibration written to {args.out}")
        if args.plot:
            print(f"figure written to {args.plot}")
    al = cal.alignment
    warnings = [*(f"accelerometer: {n}" for n in notes(acc.quality, acc.n, warnings_only=True)),
                *(f"magnetometer: {n}" for n in notes(mag.quality, mag.n, warnings_only=True)),
                *([f"accelerometer: {', '.join(acc.undetermined)} undetermined"] if acc.undetermined else []),
                *([f"magnetometer: {', '.join(mag.undetermined)} undetermined"] if mag.undetermined else []),
                *(f"alignment: {u}" for u in al.undetermined),
                *(f"alignment (posterior): {u}" for u in (cal.posterior or {}).get("undetermined", [])),
                *([f"accelerometer: {cal.static['warning']}"] if (cal.static or {}).get("mode") == "low-motion" else [])]
    for w in warnings:  # also when a fit did not converge: say what is not determined
        print(f"bayescal fit: warning: {args.file}: {w}", file=sys.stderr)
    if not converged:
        failed = [n for n, c in (("accelerometer", acc.converged), ("magnetometer", mag.converged)) if not c]
        print(f"bayescal fit: error: {args.file}: the {' and '.join(failed)} fit{'s' if len(failed) > 1 else ''} "
              "did not converge, so neither the rotation nor the "
              "dip is determined" + (f"; no calibration written to {args.out}" if args.out else "")
              + ("; no posterior sampled (--samples)" if posterior_options else "")
              + "; record more orientations", file=sys.stderr)
        return 1
    return 0


def _undetermined_title(cal, file):
    """A one-line figure title naming what is undetermined (None: the figure's own title, when all is determined)."""
    acc, al = cal.accel, cal.alignment
    if not (al.undetermined or acc.undetermined or cal.mag.undetermined):
        return None
    comps = al.undetermined_components
    rot = [c.replace("rotation about ", "") for c in comps if c.startswith("rotation")]
    named = ([f"rotation about {', '.join(rot)}"] if rot else []) + [c for c in comps if not c.startswith("rotation")]
    parts = [f"alignment NOT DETERMINED ({'; '.join(named)})"] if named else []
    for name, c in (("accel", acc), ("mag", cal.mag)):
        if c.undetermined:
            parts.append(f"{name}: {len(c.undetermined)} parameters undetermined" + ("" if c.converged else " (ran off)"))
    return f"bayescal fit {Path(file).name}: " + "; ".join(parts)


def register(sub) -> None:
    h = sub.add_parser(
        "heading", help="tilt-compensated heading for paired readings",
        description="Write the tilt-compensated heading (degrees clockwise from north, [0, 360)) of the "
                    "accelerometer x axis for each paired row, using a calibration from "
                    "'bayescal fit --sensor both'. True north when the calibration has a location (or with "
                    "--declination), magnetic north otherwise.")
    h.add_argument("calibration", help="calibration JSON from 'bayescal fit FILE --sensor both --out cal.json'")
    h.add_argument("file", help="paired readings (ax..az, mx..mz, optional t), or MotionCal Raw: lines")
    h.add_argument("--declination", type=float, default=None, metavar="DEG",
                   help="magnetic declination, degrees east (default: the calibration's location, else 0)")
    h.add_argument("--magnetic", action="store_true", help="magnetic heading even when a declination is known")
    h.add_argument("--skip-bad-rows", action="store_true", help="skip and count rows that cannot be parsed")
    h.add_argument("--out", default=None, help="output CSV (default: stdout)")
    h.set_defaults(func=run_heading)


def _paired(path, skip_bad_rows):
    from bayescal.errors import InputError
    from bayescal.readings.formats import read_readings

    readings = read_readings(path, skip_bad_rows=skip_bad_rows)
    if not {"accel", "mag"} <= set(readings.arrays):
        raise InputError(f"paired accelerometer and magnetometer columns are needed (found {', '.join(readings.columns)})",
                         path=path, hint="a CSV header ax,ay,az,mx,my,mz (optionally t), or MotionCal Raw: lines")
    return readings


def run_heading(args) -> int:
    from bayescal.calibration import load
    from bayescal.files import write_output

    cal = load(args.calibration)
    pair = cal.pair if cal.kind == "imu" and cal.pair is not None else cal  # --sensor all: its pair fit
    if pair.kind == "pair" and pair.alignment.undetermined:
        for u in pair.alignment.undetermined:
            print(f"bayescal heading: warning: {args.calibration}: alignment: {u}; headings may be off by it",
                  file=sys.stderr)
    readings = _paired(args.file, args.skip_bad_rows)
    from bayescal.cli.temperature import TemperatureColumn

    temp = TemperatureColumn(cal, "heading", args.file)(readings.temperature, {})  # read in °C already
    if args.magnetic:
        dec, north = 0.0, "magnetic"
    elif args.declination is not None:
        dec, north = args.declination, "true"
    else:
        dec = getattr(pair, "declination_deg", None)
        north = "magnetic" if dec is None else "true"
    h = cal.heading(readings.arrays["accel"], readings.arrays["mag"], dec, temperature=temp)
    cols = (["t"] if readings.time is not None else []) + [f"heading_{north}_deg"]
    lines = [",".join(cols)]
    for i, v in enumerate(h):
        cell = "nan" if v != v else f"{v:.4f}"
        lines.append((f"{readings.time[i]:.9g}," if readings.time is not None else "") + cell)
    write_output(args.out, "\n".join(lines) + "\n")
    return 0


def run_apply_both(args, cal) -> int:
    """``bayescal apply`` with a pair calibration: both sensors, the magnetometer turned into the accelerometer frame."""
    from bayescal.files import write_output

    readings = _paired(args.file, args.skip_bad_rows)
    from bayescal.cli.temperature import TemperatureColumn

    temp = TemperatureColumn(cal, "apply", args.file)(readings.temperature, {})  # read in °C already
    a, m = cal.apply(readings.arrays["accel"], readings.arrays["mag"], temperature=temp)
    cols = (["t"] if readings.time is not None else []) + ["ax", "ay", "az", "mx", "my", "mz"]
    lines = [",".join(cols)]
    for i in range(len(a)):
        vals = ([readings.time[i]] if readings.time is not None else []) + list(a[i]) + list(m[i])
        lines.append(",".join(f"{v:.9g}" for v in vals))
    write_output(args.out, "\n".join(lines) + "\n")
    return 0
