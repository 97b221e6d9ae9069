"""Pass/fail limits for a fleet of boards, from a TOML file.

Every table and key is optional; a board passes when every bound that is set holds.
Values are in the units of the readings (counts, unless the file says otherwise)::

    # limits.toml
    [fit]
    require_converged = true    # a fit that did not converge fails ("did not converge")
    require_determined = true   # fail for what the fit itself finds undetermined (bayescal.fitting.quality.undetermined)

    [offset]
    max = 400                   # |b| per axis; one number or [x, y, z]

    [scale]
    nominal = 16384             # expected scale (reading units per field unit); one number or [x, y, z];
                                # without it, each axis is compared with the mean of the three
    max_deviation = 0.03        # |k / nominal - 1|

    [misalignment]
    max = 0.035                 # |M_ij| of every free off-diagonal entry (about radians)

    [residual]
    max_percent = 1.0           # the paper's figure, 100 std(|c| - F) / F

    [coverage]
    min = 0.5                   # fraction of the sphere of directions covered (0 to 1)

    [sd]                        # largest standard error that still counts as determined
    offset = 5.0                # reading units; one number or [x, y, z]
    scale = 0.002               # as a fraction of the scale
    misalignment = 0.002

A bound on a standard error fails with the parameter's name and "undetermined"
(``"z-offset undetermined (sd 31.2 > 5)"``), the names being those of
:func:`bayescal.fitting.quality.undetermined`. The value bounds are not checked for a
parameter that is undetermined: its value means nothing, and the reason says why.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bayescal import model as _model
from bayescal.errors import InputError
from bayescal.model import derived_label
from bayescal.vocabulary import AXES

# table -> key -> kind ("number", "number3": a number or [x, y, z], "bool")
SCHEMA = {
    "fit": {"require_converged": "bool", "require_determined": "bool"},
    "offset": {"max": "number3"},
    "scale": {"nominal": "number3", "max_deviation": "number"},
    "misalignment": {"max": "number"},
    "residual": {"max_percent": "number"},
    "coverage": {"min": "number"},
    "sd": {"offset": "number3", "scale": "number", "misalignment": "number"},
}
POSITIVE = {("scale", "nominal")}  # must be > 0 (the rest >= 0)


@dataclass(frozen=True)
class Limits:
    """Bounds a board must meet; None means "not checked". See the module docstring for the TOML file."""

    require_converged: bool = True
    require_determined: bool = True
    offset_max: tuple | None = None  # (3,)
    scale_nominal: tuple | None = None  # (3,)
    scale_max_deviation: float | None = None
    misalignment_max: float | None = None
    residual_max_percent: float | None = None
    coverage_min: float | None = None
    sd_offset: tuple | None = None  # (3,)
    sd_scale: float | None = None  # relative
    sd_misalignment: float | None = None
    source: str | None = None

    # -- reading -------------------------------------------------------------
    @classmethod
    def load(cls, path) -> "Limits":
        """Read a limits TOML file; every problem is an :class:`InputError` naming the file and line."""
        import tomllib

        path = Path(path)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise InputError("no such limits file", path=str(path), hint="check the --limits path") from None
        except IsADirectoryError:
            raise InputError("is a folder, not a limits file", path=str(path), hint="pass a .toml file") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise InputError("the limits file is not UTF-8 text", path=str(path), line=raw[: e.start].count(b"\n") + 1,
                             hint="write it as a plain-text TOML file") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            msg = str(e)
            m = re.search(r"\(at line (\d+), column (\d+)\)", msg)
            what = re.sub(r"\s*\(at line \d+, column \d+\)", "", msg) or "invalid TOML"
            raise InputError(f"not valid TOML: {what}", path=str(path), line=int(m.group(1)) if m else None,
                             hint="the file holds tables like [offset] with lines like max = 400") from None
        return cls.from_dict(data, source=str(path), text=text)

    @classmethod
    def from_dict(cls, data: dict, source=None, text: str | None = None) -> "Limits":
        """Limits from the tables of a limits file, as a dict (``{"offset": {"max": 400}, ...}``)."""
        where = source if source is not None else "<limits>"
        if not isinstance(data, dict):
            raise InputError("limits must be a table of tables like [offset]", path=where)
        values = {}
        for table, entries in data.items():
            if table not in SCHEMA and not isinstance(entries, dict):
                raise InputError(f"{table!r} is outside any table", path=where, line=_line_of(text, None, table),
                                 hint=f"put it under one of {', '.join('[' + t + ']' for t in SCHEMA)}")
            if table not in SCHEMA:
                raise InputError(f"unknown table [{table}]", path=where, line=_line_of(text, table, None),
                                 hint=f"the tables are {', '.join('[' + t + ']' for t in SCHEMA)}")
            if not isinstance(entries, dict):
                raise InputError(f"{table} must be a table ([{table}] followed by key = value lines)", path=where,
                                 line=_line_of(text, None, table))
            for key, value in entries.items():
                kind = SCHEMA[table].get(key)
                line = _line_of(text, table, key)
                if kind is None:
                    raise InputError(f"unknown key {key!r} in [{table}]", path=where, line=line,
                                     hint=f"[{table}] takes {', '.join(SCHEMA[table])}")
                values[f"{table}_{key}"] = _check_value(table, key, kind, value, where, line)
        fit = {"require_converged": values.pop("fit_require_converged", True),
               "require_determined": values.pop("fit_require_determined", True)}
        return cls(**fit, **values, source=None if source is None else str(source))

    # -- checking ------------------------------------------------------------
    def check(self, cal) -> list[str]:
        """The reasons ``cal`` (a :class:`~bayescal.calibration.Calibration`) fails, empty when it passes."""
        reasons: list[str] = []
        seen: set[str] = set()

        def fail(name: str, text: str):
            if name not in seen:
                seen.add(name)
                reasons.append(text)

        if self.require_converged and not cal.converged:
            fail("converged", "did not converge")
        unc = cal.uncertainty
        k = np.abs(np.asarray(cal.scale, dtype=float))
        # bounds on the standard errors first: an undetermined parameter's value is not checked
        for i in range(3):
            name = derived_label("offset", i)
            if self.sd_offset is not None and not unc["offset"][i] <= self.sd_offset[i]:
                fail(name, f"{name} undetermined (sd {_g(unc['offset'][i])} > {_g(self.sd_offset[i])})")
        for i in range(3):
            name = derived_label("scale", i)
            if self.sd_scale is not None and not unc["scale"][i] <= self.sd_scale * k[i]:
                fail(name, f"{name} undetermined (sd {_g(100 * unc['scale'][i] / k[i])}% "
                                    f"> {_g(100 * self.sd_scale)}%)")
        free = _free_offdiagonal(cal.model)
        for i, j in free:
            name = derived_label("misalignment", (i, j))
            if self.sd_misalignment is not None and not unc["misalignment"][i, j] <= self.sd_misalignment:
                fail(name, f"{name} undetermined (sd {_g(unc['misalignment'][i, j])} > {_g(self.sd_misalignment)})")
        if self.require_determined:
            for name in cal.undetermined:
                fail(name, f"{name} undetermined")
        # values
        if self.offset_max is not None:
            for i in range(3):
                b, name = float(cal.offset[i]), derived_label("offset", i)
                if name not in seen and not abs(b) <= self.offset_max[i]:
                    fail(name, f"{name} {_g(b)} outside ±{_g(self.offset_max[i])}")
        if self.scale_max_deviation is not None:
            nominal = np.full(3, float(np.mean(k))) if self.scale_nominal is None else np.asarray(self.scale_nominal)
            for i, ax in enumerate(AXES):
                dev = k[i] / nominal[i] - 1.0
                if derived_label("scale", i) not in seen and not abs(dev) <= self.scale_max_deviation:
                    fail(derived_label("scale", i), f"{derived_label('scale', i)} deviation {_g(100 * dev, signed=True)}% "
                                        f"beyond ±{_g(100 * self.scale_max_deviation)}%")
        if self.misalignment_max is not None:
            for i, j in free:
                name = derived_label("misalignment", (i, j))
                m = float(cal.misalignment[i, j])
                if name not in seen and not abs(m) <= self.misalignment_max:
                    fail(name, f"{name} {_g(m)} outside ±{_g(self.misalignment_max)}")
        res = cal.quality.get("residual_percent")
        if self.residual_max_percent is not None and not (res is not None and res <= self.residual_max_percent):
            fail("residual", f"residual {_g(res)}% > {_g(self.residual_max_percent)}%")
        cov = cal.quality.get("coverage")
        if self.coverage_min is not None and not (cov is not None and cov >= self.coverage_min):
            fail("coverage", f"coverage {_g(cov)} < {_g(self.coverage_min)}")
        return reasons


def as_limits(limits) -> Limits:
    """A :class:`Limits` from a Limits, a path, a dict of tables, or None (the defaults)."""
    if limits is None:
        return Limits()
    if isinstance(limits, Limits):
        return limits
    if isinstance(limits, dict):
        return Limits.from_dict(limits)
    return Limits.load(limits)


def _free_offdiagonal(gauge: str) -> list:
    """Entries of M the gauge leaves free; the symmetric gauge's couplings are reported by their lower entry,
    as :func:`bayescal.fitting.quality.undetermined` names them."""

    free = _model.FREE_MISALIGNMENT.get(gauge, [])
    return [(i, j) for i, j in free if not (gauge == "symmetric" and i < j)]


def _check_value(table, key, kind, value, where, line):
    label = f"[{table}] {key}"
    if kind == "bool":
        if not isinstance(value, bool):
            raise InputError(f"{label} must be true or false, not {value!r}", path=where, line=line)
        return value
    if kind == "number3" and isinstance(value, list):
        if len(value) != 3:
            raise InputError(f"{label} must be one number or [x, y, z], not a list of {len(value)}", path=where,
                             line=line)
        return tuple(_number(label, v, where, line, (table, key) in POSITIVE) for v in value)
    if isinstance(value, list):
        raise InputError(f"{label} must be one number, not a list", path=where, line=line)
    v = _number(label, value, where, line, (table, key) in POSITIVE)
    return (v, v, v) if kind == "number3" else v


def _number(label, value, where, line, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{label} must be a number, not {value!r}", path=where, line=line,
                         hint="write numbers without quotes, e.g. max = 400")
    v = float(value)
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise InputError(f"{label} must be a {'positive' if positive else 'non-negative'} finite number, not {value!r}",
                         path=where, line=line)
    return v


def _line_of(text: str | None, table: str | None, key: str | None) -> int | None:
    """The line of ``key = ...`` in ``[table]`` (or of ``[table]`` itself), for error messages."""
    if text is None:
        return None
    current = None
    for no, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].strip()
        m = re.match(r"^\[\s*([^\]]+?)\s*\]$", s)
        if m:
            current = m.group(1).strip().strip('"')
            if key is None and current == table:
                return no
            continue
        if key is not None and current == table and re.match(rf"^[\"']?{re.escape(key)}[\"']?\s*=", s):
            return no
    return None


def _g(x, signed: bool = False) -> str:
    if x is None:
        return "n/a"
    x = float(x)
    if math.isinf(x):
        return "inf"
    return f"{x:+.3g}" if signed else f"{x:.3g}"
