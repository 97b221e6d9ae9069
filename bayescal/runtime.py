"""jax start-up, in one place: float64 on, the persistent compilation cache, and the jax import itself.

Every module that computes with jax takes ``jax`` and ``jnp`` from here
(``from bayescal.runtime import jax, jnp``), so importing any of them switches
float64 on before the first array is made. Importing this module imports jax
(about a second): the package's ``__init__`` and the CLI's dispatch load the
modules that need it only on first use.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from concurrent.futures import Future
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

__all__ = ["jax", "jnp", "enable_compilation_cache", "disable_compilation_cache", "cache_folder", "traced_once",
           "clear_compiled", "to_device", "bucket", "preload", "remember"]

_EXPORTS: dict = {"folder": None}  # where traced functions are kept (set with the compilation cache)
_MEMOS: list = []  # each traced_once function's executables, for clear_compiled
_USED: list = []  # the saved executables this process loaded or saved, in order (paths): for remember
_MARKS: dict = {}  # command key -> len(_USED) when its preload began
_HELD: set = set()  # the paths of the executables traced_once functions hold now (until clear_compiled)
_PRELOADS: dict = {}  # path -> Future of the executable preload() is loading (None where it could not)
_PRELOAD_THREADS: list = []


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
    """``fn`` (jitted; static arguments by keyword) compiled once per machine, not once per process.

    With the persistent cache on (:func:`enable_compilation_cache`, as the CLI does), the first call
    for each set of argument shapes and static values compiles ``fn`` and saves the executable
    (``jax.experimental.serialize_executable``) under the cache folder; later processes load it and
    skip tracing, lowering and the compilation cache's lookup, which together cost more than computing
    on a file of 10⁴ readings (a saved ``jax.export`` program still had to be lowered again, 40–50 ms
    each, and it set up LAPACK, 0.12 s, whether the program used it or not). The key holds the shapes
    and dtypes, the static values, jax's and jaxlib's versions, the backend and this machine's CPU (the
    code is compiled for it), ``XLA_FLAGS`` and a hash of bayescal's own source, so an edit, an upgrade
    or another machine compiles again; a file that cannot be read or run is removed and made again.
    Without the cache, or for a call under another transformation, ``fn`` runs as it is.
    """
    memo: dict = {}
    _MEMOS.append(memo)

    def call(*args, **static):
        folder = _EXPORTS["folder"]
        leaves, tree = jax.tree_util.tree_flatten(args)
        if folder is None or any(isinstance(x, jax.core.Tracer) for x in leaves):
            return fn(*args, **static)
        settings = tuple(sorted(static.items()))
        shapes = tuple(_signature(x) for x in leaves)
        run = memo.get((settings, tree, shapes), _MISSING)  # per call: no str(tree), which costs more
        if run is _MISSING:
            run = memo[(settings, tree, shapes)] = _compiled(fn, static, args, folder, name,
                                                             (name, settings, str(tree), shapes))
        return fn(*args, **static) if run is None else run(*args)

    call.__wrapped__ = fn  # the jitted function itself (its jit cache, for tests)
    return call


_MISSING = object()


def clear_compiled() -> None:
    """Let go of every program this process has compiled or loaded (jax's caches and :func:`traced_once`'s
    executables): later calls load or compile again. Each executable holds a few memory maps of its machine
    code (three to seven a program on the CPU, measured), and a process may hold ``vm.max_map_count`` (65 530 by default)
    in all; past that, compiling fails ("LLVM compilation error: Cannot allocate memory") and the process
    aborts. A process that goes on compiling new programs for hours (a test run) calls this now and then."""
    import gc

    _join_preloads()
    _PRELOADS.clear()
    _HELD.clear()
    for memo in _MEMOS:
        memo.clear()
    jax.clear_caches()
    gc.collect()


def _signature(x) -> tuple:
    """``(shape, dtype string)`` of an argument: numpy and jax arrays alike, so the two share a program."""
    dtype = getattr(x, "dtype", None)
    if dtype is not None and isinstance(dtype, np.dtype):
        return tuple(x.shape), dtype.str
    return np.shape(x), _dtype(x)


def _dtype(x) -> str:
    d = getattr(x, "dtype", None)
    return np.dtype(d).str if d is not None else np.result_type(x).str


def _compiled(fn, static, args, folder, name, key):
    """The saved executable for ``key``, loaded, or compiled and saved; None where jax cannot serialise it."""
    digest = hashlib.sha256(repr((key, jax.__version__, _jaxlib_version(), jax.default_backend(), _machine(),
                                  os.environ.get("XLA_FLAGS", ""), _source_hash())).encode()).hexdigest()[:24]
    path = folder / f"{name}-{digest}.xla"
    return _load_executable(path, fn, static) or _compile(fn, static, args, path)


def _compile(fn, static, args, path: Path):
    """Compile ``fn`` for ``args`` and save its executable at ``path``, to be loaded as it is by later processes.

    Compiled with jax's persistent cache off: an executable that cache supplies, serialised again, lacks
    kernels of its own (a later process fails with "Function ... not found")."""
    import pickle

    from jax.experimental import serialize_executable
    from jax.experimental.compilation_cache import compilation_cache

    try:
        lowered = jax.jit(partial(fn, **static)).lower(*args)
        folder = jax.config.jax_compilation_cache_dir
        jax.config.update("jax_compilation_cache_dir", None)
        compilation_cache.reset_cache()
        try:
            compiled = lowered.compile()
        finally:
            jax.config.update("jax_compilation_cache_dir", folder)
            compilation_cache.reset_cache()
        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        blob = pickle.dumps((payload, in_tree, out_tree, "lapack" in lowered.as_text()))
    except Exception:  # noqa: BLE001 - e.g. serialisation support missing: trace as usual
        return None
    _save(path, blob)
    _USED.append(str(path))
    _HELD.add(str(path))
    return compiled


def _deserialised(path: Path):
    """The executable saved at ``path``, loaded (raises where it cannot be read or loaded)."""
    import pickle

    from jax.experimental import serialize_executable

    payload, in_tree, out_tree, lapack = pickle.loads(path.read_bytes())
    if lapack:
        _lapack_ready()
    return serialize_executable.deserialize_and_load(payload, in_tree, out_tree)


def _load_executable(path: Path, fn, static):
    """The executable saved at ``path`` (None if there is none, or it cannot be read: then it is removed),
    wrapped so that should its first call fail, it is compiled and saved again (:func:`_compile`). One that
    :func:`preload` is loading is waited for, not loaded twice."""
    pending = _PRELOADS.pop(str(path), None)
    try:
        loaded = pending.result() if pending is not None else None
        if loaded is None:  # not preloaded, or the preload could not: as ever, and its error decides
            loaded = _deserialised(path)
    except FileNotFoundError:
        return None
    except Exception:  # noqa: BLE001 - damaged, or from another jax: compiled again
        _remove(path)
        return None
    _USED.append(str(path))
    _HELD.add(str(path))
    state = {"use": None}  # after the first call: what runs (the loaded executable, or what replaced it)

    def run(*args):
        if state["use"] is not None:
            return state["use"](*args)
        try:
            out = jax.block_until_ready(loaded(*args))
            state["use"] = loaded
        except Exception:  # noqa: BLE001 - an executable this jax cannot run after all: compiled again
            _remove(path)
            state["use"] = _compile(fn, static, args, path) or partial(fn, **static)
            out = state["use"](*args)
        return out

    return run


MANIFESTS = "manifests"  # in the traced folder: each command key's executables (preload, remember)


def preload(key: str) -> None:
    """Begin loading, on a thread of its own, the saved executables the last run under ``key`` used (its manifest,
    written by :func:`remember`). A command knows its key (its options and its data's size) before it imports
    what it computes with, and deserialising runs beside those imports (a 10 000-row ``bayescal fit`` loads eight,
    about 0.2 s, while optimistix, lineax and equinox import in 0.35 s): :func:`traced_once`'s first call of
    each waits for it instead of loading it. Nothing happens without the cache or a manifest; a listed file that is
    gone, damaged or from another jax is left to the first call, which loads, compiles or saves it as ever."""
    folder = _EXPORTS["folder"]
    if folder is None:
        return
    _MARKS[key] = len(_USED)
    try:
        names = json.loads((folder / MANIFESTS / _manifest_name(key)).read_text())["executables"]
        paths = [folder / str(name) for name in names]
    except (OSError, ValueError, KeyError, TypeError):  # none yet, or not one we wrote: nothing to preload
        return
    pending = {str(p): Future() for p in paths if str(p) not in _PRELOADS and str(p) not in _HELD and p.is_file()}
    if not pending:
        return
    _PRELOADS.update(pending)
    thread = threading.Thread(target=_preload_all, args=(pending,), name="bayescal-preload", daemon=True)
    if not _PRELOAD_THREADS:
        import atexit

        atexit.register(_join_preloads)  # never exit while a thread is inside XLA's loader
    _PRELOAD_THREADS.append(thread)
    thread.start()


def _preload_all(pending: dict) -> None:
    for path, future in pending.items():
        try:
            future.set_result(_deserialised(Path(path)))
        except Exception:  # noqa: BLE001 - the first call loads it itself, and deals with what is wrong
            future.set_result(None)


def _join_preloads() -> None:
    while _PRELOAD_THREADS:
        _PRELOAD_THREADS.pop().join()


def remember(key: str) -> None:
    """Write ``key``'s manifest for :func:`preload`: the saved executables loaded or made since ``preload(key)``,
    where they differ from the manifest's (a folder that cannot be written: no manifest, not wrong). What the
    preload loaded and nothing called for is let go."""
    _join_preloads()
    _PRELOADS.clear()
    folder, start = _EXPORTS["folder"], _MARKS.pop(key, None)
    names = list(dict.fromkeys(Path(p).name for p in _USED[start or 0:]))
    if folder is None or start is None or not names:
        return
    path = folder / MANIFESTS / _manifest_name(key)
    try:
        if json.loads(path.read_text()).get("executables") == names:
            return
    except (OSError, ValueError, AttributeError):
        pass
    _save(path, json.dumps({"key": key, "executables": names}, indent=1).encode())


def _manifest_name(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()[:24] + ".json"


def _remove(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def _lapack_ready() -> None:
    """Set up jax's CPU LAPACK kernels (which a saved executable calling them needs, and which lowering a
    linear-algebra operation does): lowering a 1×1 Cholesky, once a process."""
    if "lapack" not in _ONCE:
        jax.jit(jnp.linalg.cholesky).lower(jax.ShapeDtypeStruct((1, 1), np.float64))
        _ONCE["lapack"] = True


def _machine() -> str:
    """This machine's processor: its architecture and (Linux) the CPU's feature flags, hashed."""
    if "machine" not in _ONCE:
        import platform

        flags = ""
        try:
            with open("/proc/cpuinfo") as f:
                flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
        except OSError:
            pass
        _ONCE["machine"] = platform.machine() + hashlib.sha256(flags.encode()).hexdigest()[:12]
    return _ONCE["machine"]


def _jaxlib_version() -> str:
    import jaxlib

    return getattr(jaxlib, "__version__", "")


def _save(path: Path, blob) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_bytes(bytes(blob))
        os.replace(tmp, path)
    except OSError:
        pass  # a folder that cannot be written: traced again next time, not wrong


_ONCE: dict = {}


def _source_hash() -> str:
    if "hash" not in _ONCE:
        h = hashlib.sha256()
        for f in sorted(Path(__file__).resolve().parent.rglob("*.py")):
            h.update(f.read_bytes())
        _ONCE["hash"] = h.hexdigest()
    return _ONCE["hash"]
