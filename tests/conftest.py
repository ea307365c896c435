"""Shared test setup: tests run on the CPU with float32 and deterministic seeds.

The suite runs in parallel worker processes (pytest-xdist, ``-n auto`` in pyproject.toml): most
of its time is XLA compiling, one core per program. ``auto`` means one worker per core, at most
``_MAX_WORKERS`` (each worker holds its own JAX runtime and compiled programs, about 1-2 GiB).
``--dist loadfile`` keeps each test file on one worker, in file order, so a module-scoped
fixture is built once and tests that build on an earlier one's state (the annotation tool's
workspace) see it. ``pytest -n 0`` runs everything in one process.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

_MAX_WORKERS = 4


def pytest_xdist_auto_num_workers(config):
    return max(1, min(os.cpu_count() or 1, _MAX_WORKERS))
