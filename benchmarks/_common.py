"""Small shared helpers for the benchmark scripts: timing, Markdown tables, JSON results.

    from _common import time_alternating, markdown_table, write_json, environment

Kept small and stable: other benchmark scripts import it.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from typing import Any, Callable, Mapping, Sequence

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")


def block(x: Any) -> Any:
    """Wait for JAX arrays inside ``x`` (any pytree); other values pass through."""
    try:
        import jax

        return jax.block_until_ready(x)
    except ImportError:  # pragma: no cover - numpy-only scripts
        return x


def time_alternating(
    fns: Mapping[str, Callable[[], Any]], repeats: int = 5, warmup: int = 1, pause: float = 0.0
) -> dict[str, float]:
    """Median wall seconds per call of each function, runs interleaved (a b c a b c ...).

    Interleaving spreads machine noise (other processes, thermal state) evenly over the
    methods. Each function is called ``warmup`` times first (compilation) and its result is
    blocked on, so asynchronous JAX work is counted. ``pause`` seconds of sleep precede each
    timed call: thread pools (OpenBLAS, OpenMP, XLA's) keep spinning for a while after a call,
    and without the pause one library's idle spinners take cores from the next one's call,
    which a process running only one of them never sees.
    """
    for fn in fns.values():
        for _ in range(warmup):
            block(fn())
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            time.sleep(pause)
            t0 = time.perf_counter()
            block(fn())
            samples[name].append(time.perf_counter() - t0)
    return {name: statistics.median(v) for name, v in samples.items()}


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table; floats printed with 4 significant digits."""

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def environment() -> dict[str, Any]:
    """Versions and hardware, recorded next to every result."""
    env: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
    }
    try:
        import jax

        env["jax"] = jax.__version__
        env["devices"] = [str(d) for d in jax.devices()]
    except ImportError:  # pragma: no cover
        pass
    return env


def write_json(name: str, payload: dict[str, Any]) -> str:
    """Write ``benchmarks/results/<name>.json`` (with the environment) and return its path."""
    os.makedirs(RESULTS, exist_ok=True)
    path = os.path.join(RESULTS, f"{name}.json")
    data = {"benchmark": name, "environment": environment(), **payload}
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, default=float)
    os.replace(tmp, path)
    return path
