"""The ``bayescal`` command line: ``main(argv)`` is what the console script and the tests call.

Each group of subcommands lives in its own module with a ``register(subparsers)``
function; the modules import nothing heavy at top level, so ``--help`` is fast.
Exit codes: 0 success, 1 a fit that did not converge, 2 bad input or usage.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

COMMAND_MODULES = [
    "bayescal.cli.fit",
    "bayescal.cli.device",
    "bayescal.cli.pair",
    "bayescal.cli.fleet",
    "bayescal.cli.export",
    "bayescal.cli.view",
]


class _Help(argparse.HelpFormatter):
    """Every option's help ends with its default, unless the help already says it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default is not None and action.default is not False and action.default != argparse.SUPPRESS
                and "default" not in text
                and action.option_strings and action.nargs != 0):
            text += " (default: %(default)s)"
        return text


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Help)
        super().__init__(*args, **kwargs)

    def error(self, message):  # usage errors: one line, exit 2
        self.exit(2, f"{self.prog}: error: {message}; see '{self.prog} --help'\n")


def build_parser() -> argparse.ArgumentParser:
    from bayescal import __version__

    parser = _Parser(prog="bayescal", description="Calibrate 3-axis accelerometers and magnetometers from raw readings.")
    parser.add_argument("--version", action="version", version=f"bayescal {__version__}")
    parser.add_argument("--debug", action="store_true", help="show a traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for command in sub.choices.values():  # `bayescal fit --debug ...` works as well as `bayescal --debug fit ...`
        try:
            command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                                 help="show a traceback on errors")
        except argparse.ArgumentError:
            pass
    return parser


def main(argv=None) -> int:
    from bayescal.errors import BayescalError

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
        print(f"bayescal {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"bayescal {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `bayescal apply ... | head`: the reader went away
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        except (OSError, ValueError):
            pass
        print(f"bayescal {args.command}: error: the output was closed early (broken pipe)", file=sys.stderr)
        return 2
    except OSError as e:
        if args.debug:
            raise
        where = f"{e.filename}: " if getattr(e, "filename", None) else ""
        print(f"bayescal {args.command}: error: {where}{_one_line(e.strerror or e)}; check the path, its permissions "
              "and the free space", file=sys.stderr)
        return 2
    except Exception as e:  # a bug: still one line, never a traceback unless asked for
        if args.debug:
            raise
        print(f"bayescal {args.command}: internal error: {type(e).__name__}: {_one_line(e)}; "
              "rerun with --debug for the traceback and report it", file=sys.stderr)
        return 2
    return int(code or 0)


def entry(argv=None) -> None:
    """The ``bayescal`` command (``pyproject.toml``'s script, ``python -m bayescal.cli.main``): :func:`main`, then exit
    without the interpreter's last garbage collections over the millions of objects jax, optimistix and equinox made
    at import (``gc.freeze``): 0.27 s of a 10 000-row ``bayescal fit``'s 1.3–1.6 s (paired median), and about as much
    of ``python -c "import jax, optimistix"``'s own exit. Everything bayescal writes is closed by then; atexit handlers
    and the flushing of stdout and stderr run as ever. :func:`main` itself (tests, notebooks) leaves the heap alone."""
    code = main(argv)
    import gc

    gc.freeze()
    sys.exit(code)


def _one_line(e) -> str:
    return " ".join(str(e).split("\n"))


if __name__ == "__main__":  # pragma: no cover
    entry()
