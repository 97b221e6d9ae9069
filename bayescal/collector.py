"""Python's cyclic garbage collector paused over a block of work: :func:`paused`.

Where a block makes many objects that outlive a young collection but not the block (a fit command's imports of
jax and optimistix, :func:`bayescal.fit_many`'s sessions), the collections its allocations set off traverse them
again and again for nothing to collect: reference counting frees them. The block's own objects are acyclic
(tests/test_collector.py: a tray, a bad session in it too, leaves nothing for the collector), so pausing it holds
no memory back.
"""

from __future__ import annotations

import gc
import threading
from contextlib import contextmanager

_LOCK = threading.Lock()
_state = {"depth": 0, "restore": False}  # blocks running (on any thread), and whether the collector was on before


@contextmanager
def paused():
    """The cyclic collector off while the block runs (even where it raises), and after it as it was before the
    first of the blocks running at once (on several threads, or nested) began: on when it was on. A caller that
    turns the collector off inside such a block has it turned on again when the blocks end."""
    with _LOCK:
        if _state["depth"] == 0:
            _state["restore"] = gc.isenabled()
            gc.disable()
        _state["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _state["depth"] -= 1
            if _state["depth"] == 0 and _state["restore"]:
                gc.enable()
