"""One BLAS thread while a large fit computes (:func:`one_blas_thread`; :func:`with_one_blas_thread` on
``bayescal.fitting.sensor.fit``, which the API, the CLI, the pair, pooled and live fits all call).

numpy's OpenBLAS splits a product over its threads once the product is large (10⁵ readings and up), and those
threads then spin, waiting for the next product, on the cores XLA's own threads compute on. A 10⁵-reading
``bayescal.fit`` on the 2-core machine of benchmarks/RESULTS.md took 154 / 178 ms (best / median, fits in turns in
one process) with OpenBLAS's default of two threads and 135 / 155 ms with one, the difference in the compiled Newton
and chord steps (49 → 27 ms and 45 → 32 ms under cProfile); 10⁴ readings, 1 000 sessions of 500 and
``samples=2000`` on 2 000 were unchanged.

The limit is threadpoolctl's (``ThreadpoolController.limit``), taken and given back around each call, and only on
the main thread: OpenBLAS has one thread count for the whole process, and limits that overlap on several threads
put back each other's counts out of order (two fits on two threads left the process at one thread). A fit on
another thread runs with the BLAS threads it finds. The user's own numpy work outside bayescal keeps its threads.
Below :data:`FROM_ROWS` readings nothing is limited: no gain was measured at 10⁴, and threadpoolctl's import and its
scan of the loaded libraries (about 10 ms, once a process) would be a command's cost for nothing.
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from functools import wraps

FROM_ROWS = 20_000  # readings from which with_one_blas_thread limits (read at each call)
_CONTROLLER: list = []  # the ThreadpoolController, made on first use (about 5 ms to find the loaded libraries)


@contextmanager
def one_blas_thread():
    """Within, on the main thread: numpy's BLAS on one thread, the count before it put back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    if not _CONTROLLER:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER.append(ThreadpoolController())
    with _CONTROLLER[0].limit(limits=1, user_api="blas"):
        yield


def with_one_blas_thread(fn):
    """``fn(readings, ...)`` run within :func:`one_blas_thread` when ``readings`` has :data:`FROM_ROWS` rows or more."""

    @wraps(fn)
    def wrapper(readings, *args, **kwargs):
        try:
            rows = len(readings)
        except TypeError:  # not a sequence: fn says what is wrong with it
            rows = 0
        if rows < FROM_ROWS:
            return fn(readings, *args, **kwargs)
        with one_blas_thread():
            return fn(readings, *args, **kwargs)

    return wrapper
