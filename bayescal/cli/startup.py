"""What a fit command does to start quickly: the key its compiled programs are remembered and preloaded under
(`runtime.preload`), and its heavy imports without the garbage collector (:func:`fit_imports`, for every fit command)."""

from __future__ import annotations

from contextlib import contextmanager

from bayescal import collector

_NOT_IN_KEY = ("file", "out", "plot", "json", "quiet", "debug")  # what is written or said, not computed


def preload_key(args, sensor: str, rows: int, readings) -> str:
    """What decides which compiled programs a ``fit`` runs (:func:`bayescal.runtime.preload`): the sensor (``both``
    for the pair), the readings padded as the fit pads them, whether there are temperatures and times, and the
    options (the file's name and where the results go aside)."""
    from bayescal.posterior.sampler import padded_size

    options = sorted((k, v) for k, v in vars(args).items()
                     if k not in _NOT_IN_KEY and (v is None or isinstance(v, (str, int, float, bool))))
    return repr(("fit", sensor, padded_size(rows), readings.temperature is not None, readings.time is not None,
                 options))


collector_paused = collector.paused  # looked up when a fit command starts (benchmarks.startup turns it off)
"""The collector off during a fit command's imports (jax, optimistix, lineax, equinox): importing them makes a few
million objects that live as long as the process, and the collections the allocations set off traverse them again and
again: 0.20–0.25 s during a 10 000-row ``bayescal fit``'s imports (about 240 young, 21 middle and 2 full collections,
counted with ``gc.callbacks``), for nothing to collect; 0.10 s of the command's wall time (paired median)."""


@contextmanager
def fit_imports(args, sensor: str, rows: int, readings):
    """The block a fit command imports its fit in: the collector paused (:func:`collector_paused`), the compilation
    cache on, and the programs the last such fit used loading beside the imports (:func:`bayescal.runtime.preload`).
    Yields the function to call once the fit is done (:func:`bayescal.runtime.remember` of this fit's key)."""
    with collector_paused():
        from bayescal import runtime

        runtime.enable_compilation_cache()
        key = preload_key(args, sensor, rows, readings)
        runtime.preload(key)
        yield lambda: runtime.remember(key)
