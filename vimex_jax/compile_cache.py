"""A persistent XLA compilation cache, so a second process does not compile the engine again.

XLA programs are cached on disk by JAX keyed on the lowered program (its shapes, constants and
compile options) and the JAX/XLA versions, so a changed configuration or featurizer is a new
key and compiles anew; nothing stale is ever reused. The command line and :class:`~vimex_jax.
engine.Engine` turn the cache on by default; a user embedding vimex_jax in their own JAX
program keeps whatever cache settings they chose (an already configured directory wins).

Where it lives: ``$VIMEX_COMPILE_CACHE`` if set, else ``$XDG_CACHE_HOME/vimex_jax/xla`` (by
default ``~/.cache/vimex_jax/xla``). ``VIMEX_COMPILE_CACHE=off`` (or ``0``, ``none``) turns it off.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

ENV = "VIMEX_COMPILE_CACHE"
_OFF = {"", "0", "off", "none", "false", "no"}


def default_dir() -> Path | None:
    """The cache folder this process would use, or ``None`` when the environment turns it off."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in _OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "vimex_jax" / "xla"


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Turn the persistent cache on at ``path`` (default :func:`default_dir`); returns the folder.

    Does nothing (and returns the folder in use) when a cache directory is already configured,
    so a caller's own choice is kept. Returns ``None`` when the cache is off. A folder that cannot
    be created leaves the cache off rather than failing the run (compiling is only slower).
    """
    current = jax.config.jax_compilation_cache_dir
    if current:
        return Path(current)
    folder = Path(path).expanduser() if path is not None else default_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Every program of the engine is worth keeping: a small one still costs a compile.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
