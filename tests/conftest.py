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
# Compiling dominates the run, so the tests compile with XLA:CPU's lightest settings: no LLVM
# optimisation and the classic loop emitters compile the grasp and engine programs in about a
# third of the default's time; the programs run slower, which the small test sizes do not feel.
# Numbers agree with optimised builds to float rounding (two programs of one computation may
# differ in the last bits: tests compare them with a tolerance). Set before JAX starts (the CLI
# subprocesses the tests run inherit it); the cache below keys on it. Flags already in
# XLA_FLAGS win.
_FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
_flags = os.environ.get("XLA_FLAGS", "").split()
_named = {f.split("=")[0] for f in _flags}
os.environ["XLA_FLAGS"] = " ".join(_flags + [f for f in _FAST_COMPILE if f.split("=")[0] not in _named])
os.environ.setdefault("VIMEX_COMPILE_CACHE", str(Path(__file__).resolve().parent.parent / ".cache" / "xla-tests"))

from vimex_jax import compile_cache  # noqa: E402

compile_cache.enable()

_MAX_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    return max(1, min(os.cpu_count() or 1, _MAX_WORKERS))


# -- crash injection into vimex_jax.storage ------------------------------------------------------
#
# vimex_jax.storage calls ``_crash_point(stage)`` (a no-op) at each stage of an atomic write:
# "payload", "staged", "aside". These fixtures replace it, so a test can stop a write exactly at
# one stage: in this process with an exception (``fail_at``), or by killing a child process
# there (``crash_at``), which is what a power loss or SIGKILL leaves behind.

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

CRASH_EXIT_CODE = 86
_CRASH_PRELUDE = """\
import os as _os
from vimex_jax import storage as _storage
def _crash(stage, _at={stage!r}):
    if stage == _at:
        _os._exit({code})
_storage._crash_point = _crash
"""


@pytest.fixture
def fail_at(monkeypatch):
    """``fail_at(stage, error)``: the next write that reaches ``stage`` raises ``error``."""

    def install(stage: str, error: BaseException) -> None:
        from vimex_jax import storage

        def hook(reached: str) -> None:
            if reached == stage:
                raise error

        monkeypatch.setattr(storage, "_crash_point", hook)

    return install


@pytest.fixture
def crash_at():
    """``crash_at(script, stage, *args)``: run ``script`` in a fresh Python whose storage writes
    exit at once (``os._exit``, no cleanup) with CRASH_EXIT_CODE on reaching ``stage``; returns
    the CompletedProcess."""
    import os

    root = str(Path(__file__).resolve().parents[1])

    def run(script: str, stage: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        code = _CRASH_PRELUDE.format(stage=stage, code=CRASH_EXIT_CODE) + script
        env = {**os.environ, "PYTHONPATH": root, "JAX_PLATFORMS": "cpu"}
        return subprocess.run([sys.executable, "-c", code, *map(str, args)], env=env,
                              capture_output=True, text=True, timeout=timeout)

    run.exit_code = CRASH_EXIT_CODE
    return run
