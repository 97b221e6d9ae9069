"""jax start-up, in one place: float64 on, the persistent compilation cache, and the jax import itself.

Every module that computes with jax takes ``jax`` and ``jnp`` from here
(``from bayescal.runtime import jax, jnp``), so importing any of them switches
float64 on before the first array is made. Importing this module imports jax
(about a second): the package's ``__init__`` and the CLI's dispatch load the
modules that need it only on first use.
"""

from __future__ import annotations

import hashlib
import os
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

__all__ = ["jax", "jnp", "enable_compilation_cache", "disable_compilation_cache", "cache_folder", "traced_once",
           "to_device", "bucket"]

_EXPORTS: dict = {"folder": None}  # where traced functions are kept (set with the compilation cache)


def bucket(n: int, least: int) -> int:
    """``n`` rounded up to ``least``·2^j or 1.5·``least``·2^j (``least`` a power of two): the sizes data are
    padded to, so that one compiled program serves many sizes (sessions, motions)."""
    size = least
    while size < n:
        size = size * 3 // 2 if (size & (size - 1)) == 0 else size * 4 // 3
    return size


def to_device(x, dtype=None):
    """Host data (a numpy array, a number, a list) as a jax array: ``jnp.asarray(x, dtype)`` without its cost.

    ``jnp.asarray`` of a numpy array compiles a small copy program for every new shape and dtype (a few
    milliseconds each, some twenty of them in one ``bayescal fit``); ``jax.device_put`` copies without
    compiling. The result is the same: same values, dtype and weak type, not committed to a device.
    """
    if dtype is not None or isinstance(x, (list, tuple)):
        x = np.asarray(x, dtype=dtype)
    return jax.device_put(x)


def cache_folder() -> str:
    """Where compiled functions persist: ``$BAYESCAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/bayescal/jax``."""
    return os.environ.get("BAYESCAL_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "bayescal", "jax")


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so a second ``bayescal fit`` skips compiling.
    A folder that cannot be made leaves the cache off: slower, not wrong."""
    folder = cache_folder()
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", folder)
    _EXPORTS["folder"] = Path(folder) / "traced"
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def disable_compilation_cache() -> None:
    """Undo :func:`enable_compilation_cache` in this process: later calls compile in memory only, and
    :func:`traced_once` functions run their jitted function itself (a test counts its compilations)."""
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_compilation_cache_dir", None)
    _EXPORTS["folder"] = None
    compilation_cache.reset_cache()


def traced_once(fn, name: str):
    """``fn`` (jitted; static arguments by keyword) traced once per machine, not once per process.

    With the persistent cache on (:func:`enable_compilation_cache`, as the CLI does), the first call
    for each set of argument shapes and static values saves the traced, lowered program
    (``jax.export``) under the cache folder; later processes load it and skip tracing, which costs
    more than computing on a file of 10⁴ readings. The key holds the shapes and dtypes, the static
    values, jax's version and backend (a program saved on a CPU is not run on a GPU) and a hash of
    bayescal's own source, so an edit or an upgrade traces again. Without the cache, or for a call
    under another transformation, ``fn`` runs as it is.
    """
    memo: dict = {}

    def call(*args, **static):
        folder = _EXPORTS["folder"]
        leaves, tree = jax.tree_util.tree_flatten(args)
        if folder is None or any(isinstance(x, jax.core.Tracer) for x in leaves):
            return fn(*args, **static)
        settings = tuple(sorted(static.items()))
        shapes = tuple(_signature(x) for x in leaves)
        run = memo.get((settings, tree, shapes), _MISSING)  # per call: no str(tree), which costs more
        if run is _MISSING:
            key = (name, settings, str(tree), shapes)
            exported = _exported(fn, static, args, folder, name, key)
            # jit: the fast dispatch per call
            run = memo[(settings, tree, shapes)] = None if exported is None else jax.jit(exported.call)
        return fn(*args, **static) if run is None else run(*args)

    call.__wrapped__ = fn  # the jitted function itself (its jit cache, for tests)
    return call


_MISSING = object()


def _signature(x) -> tuple:
    """``(shape, dtype string)`` of an argument: numpy and jax arrays alike, so the two share a program."""
    dtype = getattr(x, "dtype", None)
    if dtype is not None and isinstance(dtype, np.dtype):
        return tuple(x.shape), dtype.str
    return np.shape(x), _dtype(x)


def _dtype(x) -> str:
    d = getattr(x, "dtype", None)
    return np.dtype(d).str if d is not None else np.result_type(x).str


def _exported(fn, static, args, folder, name, key):
    """The saved program for ``key``, loaded or made and saved; None where jax cannot export it."""
    digest = hashlib.sha256(repr((key, jax.__version__, jax.default_backend(), _source_hash())).encode()).hexdigest()[:24]
    path = folder / f"{name}-{digest}.jaxexport"
    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except FileNotFoundError:
        pass
    except Exception:  # noqa: BLE001 - a damaged or foreign file: made again below
        pass
    try:
        exported = jax.export.export(jax.jit(partial(fn, **static)))(*args)
        blob = exported.serialize()
    except Exception:  # noqa: BLE001 - e.g. serialisation support missing: trace as usual
        return None
    _save(path, blob)
    return exported


def _save(path: Path, blob) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(bytes(blob))
        os.replace(tmp, path)
    except OSError:
        pass  # a folder that cannot be written: traced again next time, not wrong


_SOURCE: dict = {}


def _source_hash() -> str:
    if "hash" not in _SOURCE:
        h = hashlib.sha256()
        for f in sorted(Path(__file__).resolve().parent.rglob("*.py")):
            h.update(f.read_bytes())
        _SOURCE["hash"] = h.hexdigest()
    return _SOURCE["hash"]
