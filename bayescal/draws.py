"""Posterior draws as numpy arrays, and the ArviZ ``xarray.DataTree`` made from them only when it is asked for.

A sampled calibration's ``draws`` (``cal.draws``) reads as an ArviZ ``DataTree`` with dims ``chain`` (the
walkers), ``draw``, ``axis`` and ``column`` (x, y, z), as it always has. The tree is built on first access
(:class:`LazyDraws`): building it imports arviz_base, xarray and pandas (about a second), which a
``bayescal fit --samples N`` that writes only the calibration file does not need. The file's summary is
computed from the arrays (:mod:`bayescal.posterior.diagnostics`); :func:`arrays` reads them from either form
without building anything.
"""

from __future__ import annotations

import warnings

import numpy as np

from bayescal.vocabulary import AXES


class Draws:
    """``posterior``: ``{name: (walkers, draws, ...)}``; ``lp``: the log posterior (walkers, draws); ``dims``:
    the names of each variable's trailing dimensions (``axis``, ``column``)."""

    def __init__(self, posterior: dict, lp, dims: dict):
        self.posterior = {k: np.asarray(v, dtype=float) for k, v in posterior.items()}
        self.lp = np.asarray(lp, dtype=float)
        self.dims = dict(dims)

    def tree(self):
        """The ArviZ ``xarray.DataTree`` (groups ``posterior`` and ``sample_stats``)."""
        from arviz_base import from_dict  # heavy: not `arviz`, which loads matplotlib

        coords = {"axis": list(AXES), "column": list(AXES)}
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Found chain dimension")  # walkers are the chains
            return from_dict({"posterior": self.posterior, "sample_stats": {"lp": self.lp}}, dims=self.dims,
                             coords=coords)


def as_tree(draws):
    """``draws`` as a DataTree (built from a :class:`Draws`; a tree, or None, as it is)."""
    return draws.tree() if isinstance(draws, Draws) else draws


def arrays(draws) -> dict | None:
    """``{name: numpy array (chain, draw, ...)}`` of the posterior group of a :class:`Draws` or a DataTree."""
    if draws is None:
        return None
    if isinstance(draws, Draws):
        return draws.posterior
    post = draws["posterior"]
    return {name: np.asarray(post[name].values) for name in post.data_vars}


class LazyDraws:
    """A dataclass field (default None) holding a :class:`Draws` and giving its DataTree, built once, when read.

    :func:`stored` reads what is held without building the tree."""

    def __set_name__(self, owner, name):
        self.name, self.slot = name, f"_{name}_held"

    def __get__(self, obj, owner=None):
        if obj is None:
            return None  # the dataclass's default
        if self.slot not in obj.__dict__ and self.name in obj.__dict__:  # pickled before the field was lazy
            obj.__dict__[self.slot] = obj.__dict__.pop(self.name)
        held = obj.__dict__.get(self.slot)
        if isinstance(held, Draws):
            held = obj.__dict__[self.slot] = held.tree()
        return held

    def __set__(self, obj, value):
        obj.__dict__[self.slot] = value


def stored(obj, name: str = "draws"):
    """What ``obj``'s :class:`LazyDraws` field ``name`` holds (a :class:`Draws`, a DataTree or None), unbuilt."""
    field = next(c.__dict__[name] for c in type(obj).__mro__ if name in c.__dict__)
    return obj.__dict__.get(field.slot, obj.__dict__.get(name))
