"""Shared test setup: tests run on the CPU with float32 and deterministic seeds."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
