"""``bayescal export CAL.json --format FORMAT``: a calibration in the form its consumer loads.

Formats: ``c`` (a C99/C++ header: :mod:`bayescal.exports.c_header`), ``ardupilot`` and ``px4``
(parameter files: :mod:`bayescal.exports.flight`), ``magneto`` (Magneto's bias and correction
matrix) and ``json`` (the calibration file, version 2). docs/exports.md gives each one's
convention.
"""

from __future__ import annotations

FORMATS = ("c", "ardupilot", "px4", "magneto", "json")


def register(sub) -> None:
    p = sub.add_parser("export", help="write a calibration for firmware: a C header, Magneto's layout, the file",
                       description="Write a calibration in the form its consumer loads: c (a C99/C++ header), "
                                   "ardupilot and px4 (parameter files), magneto (Magneto's bias and correction "
                                   "matrix) or json (the calibration file). docs/exports.md gives each convention.")
    p.add_argument("calibration", metavar="CAL.json", help="a calibration file written by bayescal fit")
    p.add_argument("--format", required=True, metavar="FORMAT", help=f"one of {', '.join(FORMATS)}")
    p.add_argument("--out", default=None, metavar="FILE", help="write here (default: stdout)")
    p.add_argument("--name", default=None, metavar="NAME",
                   help="C name of the sensor: bayescal_NAME_apply (default the sensor, accel or mag; for a pair a "
                        "prefix of both)")
    p.add_argument("--raw-unit", default=None, metavar="UNIT",
                   help="what the raw readings were in, for ardupilot and px4: uT, mG, G, nT, m/s2 or g (default: the "
                        "unit of the calibration's field)")
    p.add_argument("--field-unit", default=None, metavar="UNIT",
                   help="the unit of the calibration's field where the file does not say (a fit with --field 50 on "
                        "uT readings: uT)")
    p.add_argument("--instance", type=int, default=None, metavar="N",
                   help="which compass or accelerometer: ArduPilot 1-3 (default 1: COMPASS_OFS_X, 2: COMPASS_OFS2_X), "
                        "PX4 0-3 (default 0: CAL_MAG0_XOFF)")
    p.set_defaults(func=run_export)


def run_export(args) -> int:
    import datetime
    import os

    from bayescal.calibration import load
    from bayescal.errors import InputError
    from bayescal.files import check_output, write_output

    if args.format not in FORMATS:
        raise InputError(f"--format {args.format!r} is not one of {', '.join(FORMATS)}", hint="e.g. --format c")
    if args.out:
        check_output(args.out, inputs=[args.calibration])
    cal = load(args.calibration)
    if cal.kind == "imu" and args.format not in ("c", "json"):
        raise InputError(f"an accelerometer + gyroscope calibration exports to --format c or json, not {args.format}",
                         path=args.calibration,
                         hint="ArduPilot and PX4 measure gyro offsets at boot; export the accelerometer from a "
                              "'bayescal fit --sensor accel' file")
    if args.format == "c":
        from bayescal.exports.c_header import header

        stamp = datetime.datetime.fromtimestamp(os.stat(args.calibration).st_mtime, datetime.timezone.utc)
        text = header(cal, os.path.basename(args.calibration), stamp.strftime("%Y-%m-%d %H:%M UTC"), args.name)
    elif args.format in ("ardupilot", "px4"):
        import sys

        from bayescal.exports.flight import parameters

        text, warnings = parameters(cal, args.format, args.raw_unit, args.instance, args.field_unit)
        for w in warnings:
            print(f"bayescal export: warning: {w}", file=sys.stderr)
    elif args.format == "magneto":
        from bayescal.exports.text import magneto

        text = magneto(cal)
    else:
        from bayescal.exports.text import calibration_json

        text = calibration_json(cal)
    write_output(args.out, text)
    return 0
