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
