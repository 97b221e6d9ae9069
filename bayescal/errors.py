"""The project's own errors. The CLI prints each as one line and exits with its code."""

from __future__ import annotations


class BayescalError(Exception):
    """Base class: a problem the user can fix. ``exit_code`` is what the CLI returns."""

    exit_code = 2


class InputError(BayescalError, ValueError):
    """Bad input: a file, a row, an option. The message names where and what to do.

    ``InputError("no numeric columns", path="s.csv", line=3, hint="pass --columns")``
    reads ``s.csv:3: no numeric columns; pass --columns``.
    """

    def __init__(self, what: str, path=None, line: int | None = None, hint: str | None = None):
        self.what, self.path, self.line, self.hint = what, path, line, hint
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + what + (f"; {hint}" if hint else ""))


class NotConverged(BayescalError):
    """The fit did not converge; the message says what was tried and what to do."""

    exit_code = 1


class CannotCalibrate(InputError):
    """The readings cannot give a calibration (a still or stuck board, too little of the sphere for the noise).

    Exit code 1, like a fit that did not converge: no calibration file is written. It names the file
    and says what to do, as an :class:`InputError` does."""

    exit_code = 1


class DeviceError(BayescalError):
    """The device went away or did not do what was asked; the message says what was kept."""

    exit_code = 3

    def __init__(self, what: str, hint: str | None = None, summary=None):
        self.hint, self.summary = hint, summary
        super().__init__(what + (f"; {hint}" if hint else ""))
