"""jax start-up, in one place: float64 on, the persistent compilation cache, and the jax import itself.

Every module that computes with jax takes ``jax`` and ``jnp`` from here
(``from bayescal.runtime import jax, jnp``), so importing any of them switches
float64 on before the first array is made. Importing this module imports jax
(about a second): the package's ``__init__`` and the CLI's dispatch load the
modules that need it only on first use.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

__all__ = ["jax", "jnp", "enable_compilation_cache", "cache_folder"]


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
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
