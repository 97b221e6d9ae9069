"""The ``bayescal`` command line: ``main(argv)`` is what the console script and the tests call.

Each group of subcommands lives in its own module with a ``register(subparsers)``
function; the modules import nothing heavy at top level, so ``--help`` is fast.
Exit codes: 0 success, 1 a fit that did not converge, 2 bad input or usage.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = [
    "bayescal.cli_fit",
    "bayescal.cli_serial",
]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = _Parser(prog="bayescal", description="Calibrate 3-axis accelerometers and magnetometers from raw readings.")
    parser.add_argument("--version", action="version", version=f"bayescal {__version__}")
    parser.add_argument("--debug", action="store_true", help="show a traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    from .errors import BayescalError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        code = args.func(args)
    except BayescalError as e:
        if args.debug:
            raise
        print(f"bayescal {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"bayescal {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        if args.debug:
            raise
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"bayescal {args.command}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    return int(code or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
