"""Shared test setup: tests run on the CPU with float32 and deterministic seeds.

The suite runs in parallel worker processes (pytest-xdist, ``-n auto`` in pyproject.toml): most
of its time is XLA compiling, one core per program. ``auto`` means one worker per core, at most
``_MAX_WORKERS`` (each worker holds its own JAX runtime and compiled programs, about 1-2 GiB).
``--dist loadfile`` keeps each test file on one worker, in file order, so a module-scoped
fixture is built once and tests that build on an earlier one's state (the annotation tool's
workspace) see it. ``pytest -n 0`` runs everything in one process.

Compiling dominates the run, and many tests compile the same programs (every engine of one
config, every CLI subprocess). All workers and the CLI subprocesses they start share one
persistent XLA compilation cache (:mod:`vimex_jax.compile_cache`), in ``.cache/xla-tests`` at
the repository's top unless ``VIMEX_COMPILE_CACHE`` names another folder; the first worker to
compile a program stores it and the others load it.
"""

import os
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("VIMEX_COMPILE_CACHE", str(Path(__file__).resolve().parent.parent / ".cache" / "xla-tests"))

from vimex_jax import compile_cache  # noqa: E402

compile_cache.enable()

_MAX_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    return max(1, min(os.cpu_count() or 1, _MAX_WORKERS))
