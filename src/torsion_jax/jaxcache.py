"""JAX's persistent compilation cache for the command line: a second `torsion-jax modes rdu1` compiles nothing.

The cache lives in the user's cache directory, `$XDG_CACHE_HOME/torsion-jax/jax` (`~/.cache/torsion-jax/jax` when
`XDG_CACHE_HOME` is unset); `TORSION_JAX_CACHE_DIR` names another folder, and `TORSION_JAX_NO_CACHE=1` switches it
off. A `JAX_COMPILATION_CACHE_DIR` set by the user wins over all of these (JAX reads it itself). Every program is
cached, however short its compilation (`jax_persistent_cache_min_compile_time_secs = 0`): the CLI's programs compile
in 0.05–2 s each, and JAX's default threshold of 1 s would skip most of them.
"""

from __future__ import annotations

import os
from pathlib import Path

_OFF = ("1", "true", "yes", "on")


def cache_dir() -> Path | None:
    """Folder of the persistent compilation cache, or None when `TORSION_JAX_NO_CACHE` is set."""
    if os.environ.get("TORSION_JAX_NO_CACHE", "").strip().lower() in _OFF:
        return None
    explicit = os.environ.get("TORSION_JAX_CACHE_DIR")
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "torsion-jax" / "jax"


def enable_persistent_cache() -> Path | None:
    """Point JAX's persistent compilation cache at `cache_dir()` (before the first compilation); returns the folder.

    Does nothing (returns None) when switched off, when the folder cannot be created, or when the user configured
    JAX's cache directory already.
    """
    import jax

    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return None
    path = cache_dir()
    if path is None:
        return None
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache rather than fail
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
