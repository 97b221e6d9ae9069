"""The key under which a fit command's compiled programs are remembered and preloaded (`runtime.preload`)."""

from __future__ import annotations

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
