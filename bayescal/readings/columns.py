"""The column vocabulary, in one place for every reader (``fit``'s files and ``record``'s stream):
which header names mean an axis of which sensor, and which mean time.

``canonical_name("Acc_X")`` is ``"ax"``; units in a name are ignored (``"mag_x [uT]"``,
``"mx(uT)"``, ``"mag_x_uT"`` are all ``"mx"``); a name it does not know comes back lower-cased.
"""

from __future__ import annotations

import re

from bayescal.vocabulary import RAW_COLUMNS

TIME_NAMES = ("t", "time", "t_s", "t_host", "timestamp", "time_s")
TRIPLES = {"accel": ("ax", "ay", "az"), "mag": ("mx", "my", "mz"), "gyro": ("gx", "gy", "gz"), "xyz": ("x", "y", "z")}
AXIS_NAMES = frozenset(n for t in TRIPLES.values() for n in t) | frozenset(RAW_COLUMNS)
KNOWN = AXIS_NAMES | frozenset(TIME_NAMES) | {"ms", "millis", "us"}

ALIASES = {}  # "acc_x", "accel.x", "gyrox", "mag_x" ... -> "ax", "gx", "mx"
for _p, _words in (("a", ("acc", "accel", "a")), ("g", ("gyr", "gyro", "g")), ("m", ("mag", "m"))):
    for _w in _words:
        for _ax in "xyz":
            for _sep in ("", "_", "."):
                ALIASES[f"{_w}{_sep}{_ax}"] = _p + _ax


def canonical_name(name: str) -> str:
    """The canonical name of a header field: an axis (``ax`` … ``mz``, ``x`` … ``z``), a time name, or
    the name lower-cased with any bracketed unit removed."""
    n = re.sub(r"[\[(].*?[\])]", "", name).strip().lower()
    parts = re.split(r"[_ ]+", n)
    for k in range(len(parts), 0, -1):  # drop trailing unit words: mag_x_ut -> mag_x -> mx
        cand = "_".join(parts[:k])
        cand = ALIASES.get(cand, cand)
        if cand in KNOWN:
            return cand
    return ALIASES.get(n, n)
