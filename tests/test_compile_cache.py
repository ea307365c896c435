"""The persistent compilation cache: where it goes, how it is turned off, and that it is used.

Each case runs in a fresh interpreter, since a process configures its cache once (and this
test process already has the suite's shared one).
"""

import os
import subprocess
import sys

import pytest

_PROGRAM = """
import jax, jax.numpy as jnp
from vimex_jax import compile_cache
folder = compile_cache.enable()
print("FOLDER", folder)
jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((64, 64))).block_until_ready()
"""


def _run(env_updates, program=_PROGRAM):
    env = {k: v for k, v in os.environ.items() if k not in ("VIMEX_COMPILE_CACHE", "XDG_CACHE_HOME")}
    env.update(env_updates)
    out = subprocess.run([sys.executable, "-c", program], env=env, capture_output=True, text=True, check=True)
    return out.stdout.split("FOLDER ", 1)[1].split("\n", 1)[0]


def test_cache_written_under_the_named_folder(tmp_path):
    folder = tmp_path / "xla"
    assert _run({"VIMEX_COMPILE_CACHE": str(folder)}) == str(folder)
    assert any(name.startswith("jit_") for name in os.listdir(folder))


def test_default_folder_follows_xdg_cache_home(tmp_path):
    assert _run({"XDG_CACHE_HOME": str(tmp_path)}) == str(tmp_path / "vimex_jax" / "xla")
    assert os.listdir(tmp_path / "vimex_jax" / "xla")


@pytest.mark.parametrize("value", ["off", pytest.param("0", marks=pytest.mark.slow)])
def test_environment_turns_it_off(tmp_path, value):
    assert _run({"VIMEX_COMPILE_CACHE": value, "XDG_CACHE_HOME": str(tmp_path)}) == "None"
    assert not (tmp_path / "vimex_jax").exists()


def test_a_callers_own_cache_dir_is_kept(tmp_path):
    mine = tmp_path / "mine"
    program = f"import jax; jax.config.update('jax_compilation_cache_dir', {str(mine)!r})\n" + _PROGRAM
    assert _run({"VIMEX_COMPILE_CACHE": str(tmp_path / "ours")}, program) == str(mine)
    assert not (tmp_path / "ours").exists()


_EXPORT_PROGRAM = """
import sys, jax, jax.numpy as jnp
from typing import NamedTuple
from vimex_jax import compile_cache
compile_cache.enable()

class Out(NamedTuple):
    total: jax.Array
    noisy: jax.Array

traces = []
def fn(x, pair, key):
    traces.append(1)
    return Out(jnp.sum(x) + pair["a"] @ pair["b"], x + jax.random.normal(key, x.shape))

program = compile_cache.ExportedProgram(fn, static=sys.argv[1])
x = jnp.arange(6.0).reshape(2, 3)
pair = {"a": jnp.ones(3), "b": jnp.full(3, 2.0)}
for seed in (0, 1):
    out = program(x, pair, jax.random.key(seed))
ref = jax.jit(fn)(x, pair, jax.random.key(1))
assert isinstance(out, Out) and all(bool(jnp.array_equal(a, b)) for a, b in zip(out, ref))
print("TRACES", len(traces) - 1, "SIZE", program.cache_size(), "FILES", len(list(compile_cache.exported_dir().iterdir())))
"""


def _export_run(tmp_path, static):
    env = {k: v for k, v in os.environ.items() if k not in ("VIMEX_COMPILE_CACHE", "XDG_CACHE_HOME")}
    env["VIMEX_COMPILE_CACHE"] = str(tmp_path / "xla")
    out = subprocess.run([sys.executable, "-c", _EXPORT_PROGRAM, static], env=env, capture_output=True, text=True,
                         check=True).stdout
    words = out.split()
    return {words[i]: int(words[i + 1]) for i in range(0, len(words), 2)}


def test_an_exported_program_is_traced_once_across_processes(tmp_path):
    """The first process traces the function once for both calls (the second key is new data,
    not a new program) and writes it; the next loads it and traces nothing, with results equal
    to ``jax.jit``'s (NamedTuple outputs, dict inputs, PRNG keys); other static settings are
    another program; a damaged file is exported again."""
    assert _export_run(tmp_path, "a") == {"TRACES": 1, "SIZE": 1, "FILES": 1}
    assert _export_run(tmp_path, "a") == {"TRACES": 0, "SIZE": 1, "FILES": 1}
    assert _export_run(tmp_path, "b") == {"TRACES": 1, "SIZE": 1, "FILES": 2}
    for path in (tmp_path / "xla" / "exported").iterdir():
        path.write_bytes(path.read_bytes()[:100])
    assert _export_run(tmp_path, "a") == {"TRACES": 1, "SIZE": 1, "FILES": 2}
    assert _export_run(tmp_path, "a") == {"TRACES": 0, "SIZE": 1, "FILES": 2}


def test_without_our_cache_an_exported_program_is_plain_jit(tmp_path):
    """A cache the caller configured is theirs: nothing is written into it."""
    mine = tmp_path / "mine"
    program = (f"import jax; jax.config.update('jax_compilation_cache_dir', {str(mine)!r})\n"
               "from vimex_jax import compile_cache\ncompile_cache.enable()\n"
               "assert compile_cache.exported_dir() is None\n"
               "p = compile_cache.ExportedProgram(lambda x: x * 2, static='s')\n"
               "assert float(p(jax.numpy.ones(()))) == 2.0 and p.cache_size() == 1\n")
    subprocess.run([sys.executable, "-c", program], check=True)
    assert not (mine / "exported").exists()
