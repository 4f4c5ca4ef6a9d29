"""JAX's persistent compilation cache in a user cache folder.

A planner solve is one XLA program per mission shape (horizon, number of segments, policy,
vehicle): compiling it takes seconds, loading it from this cache a fraction of that. Entry points
(the CLI, the evaluation command, bench/plan.py) call ``enable()`` once, before their first
``jit``; library code never does (a library must not change a process-wide setting on import).

Folder: ``$DYNAWARE_JAX_CACHE`` if set, else ``$XDG_CACHE_HOME/dynaware-groundstation/jax``
(``~/.cache/dynaware-groundstation/jax``).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

_ENABLED: Path | None = None


def default_cache_dir() -> Path:
    env = os.environ.get("DYNAWARE_JAX_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "dynaware-groundstation" / "jax"


def enable(path: os.PathLike | None = None) -> Path:
    """Switch the persistent cache on (idempotent; the first call's folder wins) and return the
    folder. Every compiled program is cached, however quick its compilation was: the planner's
    small programs add up at start-up."""
    global _ENABLED
    if _ENABLED is not None:
        return _ENABLED
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create the JAX compilation cache folder {folder}: {e.strerror}") from None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    _ENABLED = folder
    return folder


def enabled() -> Path | None:
    """The folder in use, or None if ``enable`` has not been called."""
    return _ENABLED
