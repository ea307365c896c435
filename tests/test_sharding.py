"""Scale-out: sharded over (forced) host devices and over jax.distributed processes, the store
equals the one-device, one-process build."""

import os
import socket
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from vimex_jax import datasets
from vimex_jax.errors import InputError
from vimex_jax.features.classical import ClassicalFeaturizer
from vimex_jax.recognition import build, sharding
from vimex_jax.recognition.store import NegativeStore

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG = build.BuildConfig(chunk=3, batch=2, dtype="float32")


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    root = tmp_path_factory.mktemp("imgs")
    rng = np.random.default_rng(11)
    for i in range(11):
        h, w = (40, 52) if i % 2 else (48, 36)
        small = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
        cv2.imwrite(str(root / f"{i:02d}.png"), cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC))
    return str(root)


def run(args, env_extra=None, timeout=240):
    env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu", **(env_extra or {}))
    return subprocess.Popen([sys.executable, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def finish(proc, timeout=240):
    try:
        out = proc.communicate(timeout=timeout)[0].decode()
    except subprocess.TimeoutExpired:
        proc.kill()
        out = proc.communicate()[0].decode()
    assert proc.returncode == 0, out
    return out


def assert_equivalent(a: str, b: str):
    """Same ids and order exactly; fp32 globals and stats to 1e-6; fp16 spatial to one fp16 step."""
    sa, sb = NegativeStore.open(a, verify=True), NegativeStore.open(b, verify=True)
    assert len(sa) == len(sb)
    np.testing.assert_array_equal(sa.ids, sb.ids)
    assert sa.sources == sb.sources
    np.testing.assert_allclose(sa.global_chunk(0, len(sa)), sb.global_chunk(0, len(sb)), rtol=0, atol=1e-6)
    idx = np.arange(len(sa))
    np.testing.assert_allclose(sa.spatial(idx).astype(np.float32), sb.spatial(idx).astype(np.float32),
                               rtol=0, atol=1e-3)
    assert sa.stats.count == sb.stats.count
    np.testing.assert_allclose(sa.stats.sum_mean, sb.stats.sum_mean, rtol=1e-6)
    np.testing.assert_allclose(sa.stats.sum_sq, sb.stats.sum_sq, rtol=1e-6)


def test_process_chunks_partition():
    ranges = [sharding.process_chunks(10, sharding.ProcessInfo(i, 3)) for i in range(3)]
    assert ranges == [range(0, 4), range(4, 7), range(7, 10)]
    assert [len(sharding.process_chunks(2, sharding.ProcessInfo(i, 3))) for i in range(3)] == [1, 1, 0]
    with pytest.raises(InputError):
        sharding.process_chunks(4, sharding.ProcessInfo(3, 3))


DEVICES_SCRIPT = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    from vimex_jax import datasets
    from vimex_jax.features.classical import ClassicalFeaturizer
    from vimex_jax.recognition import build, sharding
    images, one, four = sys.argv[1:4]
    assert len(jax.devices()) == 4, jax.devices()
    f = ClassicalFeaturizer(image_size=28)
    # batch 6 is not a multiple of 4: the describer pads it to 8.
    cfg = build.BuildConfig(chunk=3, batch=6, dtype="float32")
    items = datasets.ImageFolder(images)
    build.build_store(items, f, one, cfg, devices=jax.devices()[:1], progress=False)
    build.build_store(items, f, four, cfg, progress=False)
    d = sharding.ShardedDescriber(f)
    x = jax.device_put(np.zeros((d.padded_size(6), 56, 56, 3), np.uint8), d.batch_sharding)
    m = jax.device_put(np.ones((d.padded_size(6), 56, 56), bool), d.batch_sharding)
    glb = sharding._describe(f, d.params, x, m)[0]
    print("shards", len(glb.sharding.device_set), [s.data.shape[0] for s in glb.addressable_shards])
    """
)


@pytest.mark.slow
def test_four_host_devices_equal_one(images, tmp_path):
    script = tmp_path / "devices.py"
    script.write_text(DEVICES_SCRIPT)
    one, four = str(tmp_path / "one"), str(tmp_path / "four")
    out = finish(run([str(script), images, one, four], {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}))
    assert "shards 4 [2, 2, 2, 2]" in out
    assert_equivalent(one, four)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two fresh processes, each compiling the whole featurization
def test_two_processes_equal_one(images, tmp_path):
    """`vimex negatives build` as 2 jax.distributed processes on 127.0.0.1 = one process."""
    single = str(tmp_path / "single")
    build.build_store(datasets.ImageFolder(images), ClassicalFeaturizer(image_size=28), single, CONFIG,
                      progress=False)
    out = str(tmp_path / "multi")
    port = free_port()
    cmd = ["-m", "vimex_jax", "negatives", "build", images, "--out", out, "--image-size", "28", "--chunk", "3",
           "--batch", "2", "--dtype", "float32", "--quiet", "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2"]
    procs = [run(cmd + ["--process-id", str(i)]) for i in range(2)]
    logs = [finish(p) for p in procs]
    # 11 images in 4 chunks: each process featurized its own two.
    assert "(process 0/2): 11 images, 2 chunks written" in logs[0], logs[0]
    assert "(process 1/2): 11 images, 2 chunks written" in logs[1], logs[1]
    assert_equivalent(single, out)
