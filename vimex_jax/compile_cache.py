"""A persistent XLA compilation cache, so a second process does not compile the engine again.

XLA programs are cached on disk by JAX keyed on the lowered program (its shapes, constants and
compile options) and the JAX/XLA versions, so a changed configuration or featurizer is a new
key and compiles anew; nothing stale is ever reused. The command line and :class:`~vimex_jax.
engine.Engine` turn the cache on by default; a user embedding vimex_jax in their own JAX
program keeps whatever cache settings they chose (an already configured directory wins).

Where it lives: ``$VIMEX_COMPILE_CACHE`` if set, else ``$XDG_CACHE_HOME/vimex_jax/xla`` (by
default ``~/.cache/vimex_jax/xla``). ``VIMEX_COMPILE_CACHE=off`` (or ``0``, ``none``) turns it off.

Finding a program in XLA's cache still means tracing and lowering it first (its key is the
lowered program), about 3 s for the engine. :class:`ExportedProgram` also keeps the lowered
program itself (``jax.export``) in the cache's ``exported/`` folder, keyed by this library's
source, the JAX version, the platform, the static settings and the inputs' structure and
shapes, so a second process skips the tracing as well.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import tempfile
import warnings
from pathlib import Path
from typing import Callable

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
    global _OURS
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
    _OURS = folder
    return folder


_OURS: Path | None = None  # the folder enable() configured (a caller's own cache is not ours)


def exported_dir() -> Path | None:
    """Where :class:`ExportedProgram` keeps its programs: ``exported/`` in the cache folder
    :func:`enable` configured, or ``None`` (cache off, or a cache the caller configured)."""
    if _OURS is None or jax.config.jax_compilation_cache_dir != str(_OURS):
        return None
    return _OURS / "exported"


@functools.cache
def source_hash() -> str:
    """A hash of every Python file of the vimex_jax package: a program exported by other code
    is never reused."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


class ExportedProgram:
    """``jax.jit(fn)`` whose lowered program is kept on disk (:func:`exported_dir`), so that a
    later process loads it instead of tracing ``fn`` again; XLA's own cache then supplies the
    compiled code. Results equal the jitted function's.

    fn:       a pure function of array pytrees (PRNG key arrays allowed).
    static:   a string naming everything ``fn`` closes over that changes its program (a
              config's ``repr``, a featurizer's identity); it is part of the key.
    compiler_options: XLA options for the compiled call.

    Without an :func:`exported_dir` it is plain ``jax.jit``. A program that cannot be exported,
    written or read back falls back to tracing (with a warning where exporting failed), so the
    disk copy only ever saves time.
    """

    def __init__(self, fn: Callable, static: str, compiler_options: dict | None = None):
        self._fn = fn
        self._static = static
        self._options = dict(compiler_options or {})
        self._jit = jax.jit(fn, compiler_options=self._options or None)
        self._calls: dict = {}

    def cache_size(self) -> int:
        """Input structures this object has a program for (1 after any number of same-shape calls)."""
        return len(self._calls) if exported_dir() is not None else self._jit._cache_size()

    def __call__(self, *args):
        folder = exported_dir()
        if folder is None:
            return self._jit(*args)
        flat, in_tree = jax.tree.flatten(args)
        # PRNG keys travel as their raw data (an exported program's inputs are plain arrays).
        impls = [jax.random.key_impl(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else None
                 for x in flat]
        data = [x if impl is None else jax.random.key_data(x) for x, impl in zip(flat, impls)]
        avals = tuple((tuple(x.shape), str(x.dtype), str(impl)) for x, impl in zip(flat, impls))
        entry = self._calls.get((in_tree, avals))
        if entry is None:
            entry = self._calls[(in_tree, avals)] = self._program(folder, data, in_tree, impls, avals)
        call, out_tree = entry
        return jax.tree.unflatten(out_tree, call(*data))

    def _program(self, folder: Path, data, in_tree, impls, avals):
        """(jitted call on the flat data, output treedef): read from ``folder`` or exported."""
        from jax import export

        digest = hashlib.sha256(repr((source_hash(), jax.__version__, jax.lib.__version__, jax.default_backend(),
                                      jax.devices()[0].device_kind, self._static, sorted(self._options.items()),
                                      str(in_tree), avals)).encode()).hexdigest()[:32]
        path = folder / f"{digest}.bin"
        options = self._options or None
        try:
            blob, out_tree = pickle.loads(path.read_bytes())
            return jax.jit(export.deserialize(blob).call, compiler_options=options), out_tree
        except Exception:  # noqa: BLE001 - absent, damaged or unreadable: export anew
            pass
        box = {}

        def flat_fn(*xs):
            xs = [x if impl is None else jax.random.wrap_key_data(x, impl=impl) for x, impl in zip(xs, impls)]
            leaves, box["out_tree"] = jax.tree.flatten(self._fn(*jax.tree.unflatten(in_tree, xs)))
            return leaves

        try:
            exp = export.export(jax.jit(flat_fn))(*data)
            blob = exp.serialize()
        except Exception as err:  # noqa: BLE001 - an unexportable program still runs, traced
            warnings.warn(f"vimex_jax: could not export the program ({type(err).__name__}: {err}); "
                          "it is traced in every process", stacklevel=3)
            jitted = jax.jit(flat_fn, compiler_options=options)
            jitted.lower(*data)  # fills box["out_tree"]
            return jitted, box["out_tree"]
        tmp = None
        try:  # written whole or not at all: a reader never sees half a program
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=folder, delete=False, suffix=".tmp") as f:
                tmp = f.name
                f.write(pickle.dumps((bytes(blob), box["out_tree"])))
            os.replace(tmp, path)
        except OSError:  # a read-only or full cache: the program still runs
            if tmp is not None and os.path.exists(tmp):
                os.unlink(tmp)
        return jax.jit(exp.call, compiler_options=options), box["out_tree"]
