"""Converted-weights directories: orbax round trip, metadata, atomic writes, damage detection."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pytest

from vimex_jax import storage
from vimex_jax.backbone import checkpoint, convert, dinov2
from vimex_jax.errors import FileFormatError


def hub_state_dict(d=64, depth=2, grid=4, hidden=None, registers=0, seed=0) -> dict[str, np.ndarray]:
    """A random state dict with torch-hub DINOv2 key names and shapes (tiny sizes)."""
    rng = np.random.default_rng(seed)
    h = hidden or 4 * d
    r = lambda *s: rng.normal(0, 0.02, s).astype(np.float32)  # noqa: E731
    sd = {
        "cls_token": r(1, 1, d),
        "pos_embed": r(1, 1 + grid * grid, d),
        "mask_token": r(1, d),
        "patch_embed.proj.weight": r(d, 3, 14, 14),
        "patch_embed.proj.bias": r(d),
        "norm.weight": 1 + r(d),
        "norm.bias": r(d),
    }
    if registers:
        sd["register_tokens"] = r(1, registers, d)
    for i in range(depth):
        b = f"blocks.{i}"
        sd |= {
            f"{b}.norm1.weight": 1 + r(d), f"{b}.norm1.bias": r(d),
            f"{b}.attn.qkv.weight": r(3 * d, d), f"{b}.attn.qkv.bias": r(3 * d),
            f"{b}.attn.proj.weight": r(d, d), f"{b}.attn.proj.bias": r(d),
            f"{b}.ls1.gamma": r(d),
            f"{b}.norm2.weight": 1 + r(d), f"{b}.norm2.bias": r(d),
            f"{b}.mlp.fc1.weight": r(h, d), f"{b}.mlp.fc1.bias": r(h),
            f"{b}.mlp.fc2.weight": r(d, h), f"{b}.mlp.fc2.bias": r(d),
            f"{b}.ls2.gamma": r(d),
        }
    return sd


def save_pth(sd, path):
    import torch

    torch.save({k: torch.from_numpy(v) for k, v in sd.items()}, path)
    return path


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        x.shape == y.shape and x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb)
    )


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ckpt")
    src = save_pth(hub_state_dict(), tmp / "tiny_pretrain.pth")
    config, params = convert.load(src)
    return src, config, params


def test_round_trip_equal_params_and_metadata(converted, tmp_path):
    src, config, params = converted
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    cfg2, params2, meta = checkpoint.load_params(out)
    assert cfg2 == config
    assert leaves_equal(params, params2)
    assert meta["variant"] == config.variant and meta["format_version"] == checkpoint.FORMAT_VERSION
    assert meta["source"]["name"] == "tiny_pretrain.pth"
    assert meta["source"]["sha256"] == checkpoint.sha256_file(src)
    assert meta["interpolation"] == config.interpolation.value == "scale_offset"
    # The converted kernel is the hub's (out, in) weight transposed: the file, not just itself.
    sd = hub_state_dict()
    np.testing.assert_array_equal(
        np.asarray(params2["blocks"][1]["attn"]["qkv"]["kernel"].value), sd["blocks.1.attn.qkv.weight"].T
    )
    # No temporary directories left beside the result.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


def test_official_variant_round_trip_with_registers(tmp_path):
    # Real ViT-S/14 shapes with registers would take 90 MB; a random init of the config is enough
    # to check the registry of config class, variant name and interpolation policy.
    cfg = dinov2.DinoV2Config(variant="tiny_reg", embed_dim=32, depth=1, num_heads=2, num_register_tokens=4,
                              pos_grid=3, interpolation="size_antialias")
    params = dinov2.init_params(cfg, jax.random.key(1))
    checkpoint.save_params(tmp_path / "w", cfg, params)
    cfg2, params2, meta = checkpoint.load_params(tmp_path / "w")
    assert cfg2 == cfg and leaves_equal(params, params2)
    assert meta["interpolation"] == "size_antialias" and meta["source"] is None


def test_overwrite_is_atomic_and_replaces(converted, tmp_path):
    src, config, params = converted
    out = tmp_path / "w"
    checkpoint.save_params(out, config, params, source_path=src)
    doubled = jax.tree.map(lambda x: x * 2, params)
    checkpoint.save_params(out, config, doubled, source_path=src)
    _, back, _ = checkpoint.load_params(out)
    assert leaves_equal(doubled, back)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


@pytest.mark.parametrize("stage", ["payload", "staged", "aside"])
def test_failed_save_leaves_the_old_directory(converted, tmp_path, monkeypatch, fail_at, stage):
    src, config, params = converted
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    before = json.loads((out / checkpoint.METADATA_FILE).read_text())
    fail_at(stage, RuntimeError("disk full"))
    with pytest.raises(RuntimeError, match="disk full"):
        checkpoint.save_params(out, config, jax.tree.map(lambda x: x * 3, params), source_path=src)
    assert json.loads((out / checkpoint.METADATA_FILE).read_text()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]
    monkeypatch.undo()
    _, back, _ = checkpoint.load_params(out)
    assert leaves_equal(params, back)


CRASH_SCRIPT = """
import sys
import jax
from vimex_jax.backbone import checkpoint
config, params, _ = checkpoint.load_params(sys.argv[1])
checkpoint.save_params(sys.argv[1], config, jax.tree.map(lambda x: x * 3, params))
print("save finished", flush=True)
"""


# Every stage of the atomic write is crash-tested in test_storage.py; here the payload stage
# runs by default and the other two with -m slow (each is a fresh process).
@pytest.mark.parametrize("stage", ["payload", pytest.param("staged", marks=pytest.mark.slow),
                                   pytest.param("aside", marks=pytest.mark.slow)])
def test_crash_mid_save_leaves_the_old_directory(converted, tmp_path, crash_at, stage):
    src, config, params = converted
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    proc = crash_at(CRASH_SCRIPT, stage, out)
    assert proc.returncode == crash_at.exit_code, proc.stderr
    # A crash between the renames leaves only the aside copy; loading moves it back.
    _, back, meta = checkpoint.load_params(out)
    assert leaves_equal(params, back) and meta["source"]["name"] == src.name
    checkpoint.save_params(out, config, params)  # the next save clears what the crash left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


def _largest_data_file(out):
    files = [p for p in (out / checkpoint.PARAMS_DIR).rglob("*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def test_truncated_checkpoint_is_refused_naming_the_file(converted, tmp_path):
    src, config, params = converted
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    victim = _largest_data_file(out)
    with open(victim, "r+b") as f:
        f.truncate(victim.stat().st_size // 2)
    with pytest.raises(FileFormatError, match=f"{victim.name}.*truncated"):
        checkpoint.load_params(out)


def test_corrupt_checkpoint_is_refused_naming_the_file(converted, tmp_path):
    src, config, params = converted
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    victim = _largest_data_file(out)
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF  # same size, one flipped byte
    victim.write_bytes(bytes(data))
    with pytest.raises(FileFormatError, match=f"{victim.name}.*corrupt"):
        checkpoint.load_params(out)
    # Without hashing, orbax itself must fail or return the flipped value, never crash obscurely.
    try:
        _, back, _ = checkpoint.load_params(out, verify=False)
    except FileFormatError as err:
        assert str(out) in str(err)
    else:
        assert not leaves_equal(params, back)


def test_bad_metadata_and_missing_pieces(converted, tmp_path):
    src, config, params = converted
    with pytest.raises(FileFormatError, match="no such weights directory"):
        checkpoint.load_params(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileFormatError, match="vimex weights convert"):
        checkpoint.load_params(tmp_path / "empty")
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    meta_path = out / checkpoint.METADATA_FILE
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps(meta | {"format_version": 99}))
    with pytest.raises(FileFormatError, match="format version 99"):
        checkpoint.load_params(out)
    meta_path.write_text("{ not json")
    with pytest.raises(FileFormatError, match=f"{checkpoint.METADATA_FILE}: corrupt metadata"):
        checkpoint.load_params(out)
    meta_path.write_text(json.dumps(meta))
    os.remove(_largest_data_file(out))
    with pytest.raises(FileFormatError, match="missing from the checkpoint"):
        checkpoint.load_params(out)


def test_params_that_do_not_fit_the_config_are_refused(converted, tmp_path):
    src, config, params = converted
    out = checkpoint.save_params(tmp_path / "w", config, params, source_path=src)
    meta_path = out / checkpoint.METADATA_FILE
    meta = json.loads(meta_path.read_text())
    meta["config"]["depth"] = 3  # the stored tree has two blocks
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(FileFormatError, match=f"{checkpoint.METADATA_FILE}: checksum mismatch"):
        checkpoint.load_params(out)
    storage.write_manifest(meta_path, meta)  # consistent metadata that disagrees with the params
    with pytest.raises(FileFormatError, match=f"{checkpoint.PARAMS_DIR}: cannot restore"):
        checkpoint.load_params(out)
