"""``bayescal fit --sensor both``, field references (``--lat/--lon/--alt/--date``), ``--static``, ``bayescal heading``.

The ``fit`` parser itself lives in :mod:`bayescal.cli_fit`; it calls
:func:`add_fit_arguments` for the options here and hands ``--sensor both`` to
:func:`run_fit_both`. Nothing heavy is imported at module level.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

STATIC_CHOICES = ("auto", "all", "rows", "time")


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
                        "else all), all (every row is a pose), rows (detect pauses by row index), "
                        "time (detect pauses with the time column)")
    j.add_argument("--accel-model", default=None, help="gauge for the accelerometer with --sensor both (default triangular)")
    j.add_argument("--mag-model", default=None, help="gauge for the magnetometer with --sensor both (default symmetric)")


def location_of(args) -> dict | None:
    from .errors import InputError

    lat, lon = getattr(args, "lat", None), getattr(args, "lon", None)
    if lat is None and lon is None:
        if getattr(args, "date", None) is not None:
            raise InputError("--date needs a location", hint="pass --lat and --lon too")
        return None
    if lat is None or lon is None:
        raise InputError("a location needs both --lat and --lon")
    return {"lat": lat, "lon": lon, "alt_m": getattr(args, "alt", 0.0) or 0.0, "date": getattr(args, "date", None)}


def _check_static(args):
    from .errors import InputError

    mode = getattr(args, "static", "auto") or "auto"
    if mode not in STATIC_CHOICES:
        raise InputError(f"unknown --static {mode!r}", hint=f"choose one of {', '.join(STATIC_CHOICES)}")
    return mode


def prepare_single(args, readings, data, sensor):
    """For a one-sensor fit: ``(rows to fit, field, unit, extra)`` from the location and ``--static``.

    An accelerometer with a time column (or ``--static rows/time``) is reduced
    to one pose per static interval; a location sets the field (normal gravity
    in m/s² or the model's µT) unless ``--field`` is given.
    """
    from .joint import references, select_static, _pose_means

    extra = {}
    field, unit = args.field, None
    ref = references(location_of(args))
    if ref is not None:
        extra["reference"] = ref
        if field is None:
            field, unit = (ref["gravity_m_s2"], "m/s^2") if sensor == "accel" else (ref["model"]["total_uT"], "uT")
    mode = _check_static(args)
    if sensor == "accel" and not (mode == "auto" and readings.time is None):
        mode, intervals = select_static(data, readings.time, mode, source=args.file)
        if intervals is not None:
            extra["static"] = {"mode": mode, "poses": len(intervals), "intervals": [list(map(int, iv)) for iv in intervals]}
            extra["_report_lines"] = [f"  static poses: {len(intervals)} detected ({mode})"]
            data = _pose_means(data, intervals)
    return data, field, unit, extra


def run_fit_both(args) -> int:
    """``bayescal fit FILE --sensor both``."""
    from .cli_fit import enable_compilation_cache
    from .errors import InputError
    from .io import read_readings

    if args.columns is not None:
        raise InputError("--columns picks one sensor's three columns; --sensor both reads ax..az and mx..mz",
                         hint="name the columns ax,ay,az,mx,my,mz in the header")
    if args.model is not None:
        raise InputError("--model sets one sensor's gauge", hint="with --sensor both use --accel-model and --mag-model")
    if args.field is not None:
        raise InputError("--field sets one sensor's field", hint="with --sensor both give a location (--lat/--lon) instead")
    mode = _check_static(args)
    readings = read_readings(args.file, skip_bad_rows=args.skip_bad_rows)
    if not {"accel", "mag"} <= set(readings.arrays):
        raise InputError(f"--sensor both needs accelerometer and magnetometer columns (found {', '.join(readings.columns)})",
                         path=args.file, hint="a CSV header ax,ay,az,mx,my,mz (optionally t), or MotionCal Raw: lines")
    enable_compilation_cache()
    from .joint import fit_pair

    cal = fit_pair(readings.arrays["accel"], readings.arrays["mag"], readings.time, static=mode,
                   accel_model=args.accel_model, mag_model=args.mag_model, location=location_of(args),
                   source=args.file)
    from .joint import accel_of

    acc = accel_of(cal)
    converged = cal.converged and acc.converged
    if readings.skipped:
        cal.quality["skipped_rows"] = readings.skipped
    written = bool(args.out) and converged  # never a calibration that ran off
    if written:
        cal.save(args.out)
    if args.json:
        print(json.dumps(cal.to_json(), indent=2))
    else:
        print(f"{args.file}: {readings.n} paired readings" + (f" ({readings.skipped} bad rows skipped)" if readings.skipped else ""))
        print(report_pair(cal))
        if written:
            print(f"calibration written to {args.out}")
    if not converged:
        which = " and ".join(n for n, c in (("accelerometer", acc.converged), ("magnetometer", cal.converged)) if not c)
        print(f"bayescal fit: error: {args.file}: the {which} fit did not converge"
              + (f"; no calibration written to {args.out}" if args.out else "") + "; record more orientations",
              file=sys.stderr)
        return 1
    al = cal.extra["_alignment"]
    warnings = [*(f"accelerometer: {u}" for u in acc.undetermined), *(f"magnetometer: {u}" for u in cal.undetermined),
                *al.undetermined]
    for w in warnings:
        print(f"bayescal fit: warning: {args.file}: {w}", file=sys.stderr)
    return 0


def report_pair(cal) -> str:
    """The plain-text report of a pair calibration."""
    from .joint import accel_of, alignment_of

    acc, al = accel_of(cal), alignment_of(cal)
    st = cal.extra.get("static", {})
    lines = ["accelerometer", "-------------", acc.summary()]
    if st.get("mode") in ("rows", "time"):
        lines.append(f"  static poses: {st.get('poses')} detected ({st.get('mode')}), {st.get('distinct')} distinct")
    else:
        lines.append(f"  static poses: every row ({st.get('poses')})")
    lines += ["", "magnetometer (own frame, symmetric gauge)", "-----------------------------------------", cal.summary(), ""]
    lines += ["alignment (paper §4)", "--------------------", al.summary()]
    rm = cal.extra["alignment"].get("mag_matrix_in_accel_frame")
    rm_sd = cal.extra["alignment"].get("mag_matrix_in_accel_frame_sd")
    lines.append("magnetometer matrix in the accelerometer frame, R·A_m" + (" (± sd)" if rm_sd else "") + ":")
    for i, row in enumerate(rm):
        cells = [f"{v:>13.6g}" + (f" ± {rm_sd[i][j]:.2g}" if rm_sd else "") for j, v in enumerate(row)]
        lines.append("  [" + "  ".join(cells) + "]")
    ref = cal.extra.get("reference")
    if isinstance(ref, dict):
        mdl, loc = ref["model"], ref["location"]
        lines += ["", f"reference at {loc['lat']:.5f}, {loc['lon']:.5f}, {loc['alt_m']:.0f} m ({mdl['edition']}, {mdl['decimal_year']:.2f}):",
                  f"  field {mdl['total_uT']:.3f} µT, inclination {mdl['inclination_deg']:.3f} ± {mdl.get('inclination_sd_deg') or 0:.2f} deg, "
                  f"declination {mdl['declination_deg']:.3f} deg; gravity {ref['gravity_m_s2']:.6f} m/s²",
                  f"  estimated dip - model inclination: {ref['dip_minus_model_deg']:+.3f} ± {ref['dip_minus_model_sd_deg']:.3f} deg"]
        if mdl.get("warning"):
            lines.append(f"  WARNING: {mdl['warning']}")
        if ref["dip_minus_model_deg"] * mdl["inclination_deg"] < 0 and abs(al.dip_deg + mdl["inclination_deg"]) < abs(ref["dip_minus_model_deg"]):
            lines.append("  the estimated dip has the wrong sign: does the accelerometer report gravity (down) instead of "
                         "specific force (up at rest)? Negate its axes and refit.")
    return "\n".join(lines)


# -- bayescal heading ---------------------------------------------------------------------------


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
    from .errors import InputError
    from .io import read_readings

    readings = read_readings(path, skip_bad_rows=skip_bad_rows)
    if not {"accel", "mag"} <= set(readings.arrays):
        raise InputError(f"paired accelerometer and magnetometer columns are needed (found {', '.join(readings.columns)})",
                         path=path, hint="a CSV header ax,ay,az,mx,my,mz (optionally t), or MotionCal Raw: lines")
    return readings


def run_heading(args) -> int:
    from .calibration import Calibration, write_atomic
    from .joint import declination_of, heading_of_calibration

    cal = Calibration.load(args.calibration)
    readings = _paired(args.file, args.skip_bad_rows)
    if args.magnetic:
        dec, north = 0.0, "magnetic"
    elif args.declination is not None:
        dec, north = args.declination, "true"
    else:
        dec = declination_of(cal)
        north = "magnetic" if dec is None else "true"
    h = heading_of_calibration(cal, readings.arrays["accel"], readings.arrays["mag"], dec)
    cols = (["t"] if readings.time is not None else []) + [f"heading_{north}_deg"]
    lines = [",".join(cols)]
    for i, v in enumerate(h):
        cell = "nan" if v != v else f"{v:.4f}"
        lines.append((f"{readings.time[i]:.9g}," if readings.time is not None else "") + cell)
    text = "\n".join(lines) + "\n"
    if args.out:
        write_atomic(Path(args.out), text)
    else:
        sys.stdout.write(text)
    return 0


def run_apply_both(args, cal) -> int:
    """``bayescal apply`` with a pair calibration: both sensors, the magnetometer turned into the accelerometer frame."""
    from .calibration import write_atomic
    from .joint import apply_pair

    readings = _paired(args.file, args.skip_bad_rows)
    a, m = apply_pair(cal, readings.arrays["accel"], readings.arrays["mag"])
    cols = (["t"] if readings.time is not None else []) + ["ax", "ay", "az", "mx", "my", "mz"]
    lines = [",".join(cols)]
    for i in range(len(a)):
        vals = ([readings.time[i]] if readings.time is not None else []) + list(a[i]) + list(m[i])
        lines.append(",".join(f"{v:.9g}" for v in vals))
    text = "\n".join(lines) + "\n"
    if args.out:
        write_atomic(Path(args.out), text)
    else:
        sys.stdout.write(text)
    return 0
