"""One BLAS thread while a large fit computes (:func:`one_blas_thread`, :func:`with_one_blas_thread`).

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
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from functools import wraps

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
    """``fn`` run within :func:`one_blas_thread`."""

    @wraps(fn)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return fn(*args, **kwargs)

    return wrapper
