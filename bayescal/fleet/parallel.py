"""The fleet's work on threads: batches of vmapped solves, and numpy batches of sessions.

XLA runs a call on the thread that makes it, and numpy lets go of the GIL in its array operations, so
two threads keep the 2-core machine's two cores busy (:func:`in_batches`: 1.8× on the batched LM;
:func:`threaded`: 1.5× on the start costs, covariances and closed-form starts of 1 000 sessions).
"""

from __future__ import annotations

import numpy as np

from bayescal.runtime import jax


def chunks(groups: dict, size: int) -> list:
    """``[(key, items)]``: each group's items cut into chunks of ``size``."""
    return [(key, items[lo:lo + size]) for key, items in groups.items() for lo in range(0, len(items), size)]


def threaded(fn, parts: list, threads: int) -> None:
    """``fn(part)`` for each part, on ``threads`` threads; each session's numbers are the same in any part."""
    if len(parts) > 1 and threads > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            list(ex.map(fn, parts))
    else:
        for part in parts:
            fn(part)


def in_batches(items, batch_size: int, threads: int, fn) -> list:
    """``fn(take)`` on ``items`` cut into batches of at most ``batch_size``, each padded to
    :func:`padded_batch` with copies of its first item (discarded): ``[(chunk, result)]``.

    The batches run on ``threads`` threads (one thread dispatching asynchronously gained nothing).
    The first batch runs alone, so a new shape compiles once.
    """
    work = []
    for lo in range(0, len(items), batch_size):
        chunk = np.asarray(items[lo:lo + batch_size])
        size = min(padded_batch(len(chunk)), max(batch_size, len(chunk)))
        work.append((chunk, np.concatenate([chunk, np.repeat(chunk[:1], size - len(chunk))])))
    if not work:
        return []

    def call(take):
        return jax.block_until_ready(fn(take))

    first = call(work[0][1])
    if len(work) == 1 or threads < 2:
        results = [first] + [call(take) for _, take in work[1:]]
    else:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(threads) as ex:
            results = [first] + list(ex.map(call, [take for _, take in work[1:]]))
    return [(chunk, res) for (chunk, _), res in zip(work, results)]


def padded_batch(n: int) -> int:
    """Batches are padded to a power of 4 (1, 4, 16, 64, ...): few shapes to compile, at most 4× the work
    for a small remainder, where the per-call overhead dominates anyway."""
    size = 1
    while size < n:
        size *= 4
    return size


def on_device(*arrays):
    """The host arrays (a pytree) on the device in one transfer: one dispatch, not one an array (each ~20 µs
    holding the GIL, which the tray's pipelines share)."""
    return jax.device_put(arrays)
