"""The checkpoint converter: both key layouts, file formats, variant inference, strictness."""

from __future__ import annotations

import dataclasses
import re

import jax
import numpy as np
import pytest
from test_dinov2_torchref import hf_model, hf_state_dict, hf_to_hub

from vimex_jax.backbone import convert, dinov2
from vimex_jax.backbone.interpolate import Interpolation
from vimex_jax.errors import FileFormatError, MismatchError


@pytest.fixture(scope="module")
def tiny():
    """A random transformers model with registers and SwiGLU, its config, and both key layouts."""
    model = hf_model(registers=4, swiglu=True, depth=2)
    c = model.config
    cfg = dinov2.DinoV2Config(variant="tiny", embed_dim=c.hidden_size, depth=c.num_hidden_layers,
                              num_heads=c.num_attention_heads, num_register_tokens=4, ffn="swiglu", pos_grid=16)
    hf_sd = hf_state_dict(model)
    return model, cfg, hf_sd, hf_to_hub(hf_sd)


def _flat(params) -> dict:
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(params)}


def _assert_same(a, b):
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)


def test_hub_and_transformers_layouts_give_identical_params(tiny, tmp_path):
    model, cfg, hf_sd, hub_sd = tiny
    cfg_hf, from_hf = convert.convert_state_dict(hf_sd, cfg)
    cfg_hub, from_hub = convert.convert_state_dict(hub_sd, cfg)
    _assert_same(from_hf, from_hub)
    # Same architecture, but the file decides the interpolation (both SIZE_ANTIALIAS with registers).
    assert cfg_hf == cfg_hub == dataclasses.replace(cfg, interpolation=Interpolation.SIZE_ANTIALIAS)
    # The file layout transformers writes (attention.attention.query, mlp.weights_in) as well.
    model.save_pretrained(tmp_path / "hf")
    on_disk = convert.load_state_dict(tmp_path / "hf" / "model.safetensors")
    assert any(".attention.attention.query." in k for k in on_disk)
    assert any(".mlp.weights_in." in k for k in on_disk)
    _assert_same(convert.convert_state_dict(on_disk, cfg)[1], from_hub)
    # Values land where the hub names say: qkv is the (out, in) weight transposed, w12 = [gate | up].
    np.testing.assert_array_equal(from_hub["blocks"][1]["attn"]["qkv"]["kernel"].value, hub_sd["blocks.1.attn.qkv.weight"].T)
    w12 = np.asarray(from_hf["blocks"][0]["mlp"]["w12"]["kernel"].value)
    h = cfg.ffn_hidden
    np.testing.assert_array_equal(w12[:, :h], hf_sd["encoder.layer.0.mlp.gate_proj.weight"].T)
    np.testing.assert_array_equal(w12[:, h:], hf_sd["encoder.layer.0.mlp.up_proj.weight"].T)
    np.testing.assert_array_equal(
        from_hub["patch_embed"]["proj"]["kernel"].value, hub_sd["patch_embed.proj.weight"].transpose(2, 3, 1, 0)
    )


def test_file_formats_round_trip(tiny, tmp_path):
    import torch
    from safetensors.numpy import save_file

    _, cfg, _, hub_sd = tiny
    ref = convert.convert_state_dict(hub_sd, cfg)[1]
    save_file(hub_sd, str(tmp_path / "w.safetensors"))
    torch.save({k: torch.from_numpy(v) for k, v in hub_sd.items()}, tmp_path / "w.pth")
    # A training checkpoint: wrapped in "teacher" with a "backbone." prefix, weights in bfloat16-safe fp32.
    torch.save({"teacher": {f"backbone.{k}": torch.from_numpy(v) for k, v in hub_sd.items()}}, tmp_path / "t.pt")
    for name in ("w.safetensors", "w.pth", "t.pt"):
        sd = convert.load_state_dict(tmp_path / name)
        assert all(isinstance(v, np.ndarray) for v in sd.values())
        _assert_same(convert.convert_state_dict(sd, cfg)[1], ref)
    # bfloat16 tensors come back as float32.
    torch.save({k: torch.from_numpy(v).bfloat16() for k, v in hub_sd.items()}, tmp_path / "b.bin")
    sd = convert.load_state_dict(tmp_path / "b.bin")
    assert sd["pos_embed"].dtype == np.float32
    np.testing.assert_allclose(sd["pos_embed"], hub_sd["pos_embed"], rtol=1e-2, atol=1e-3)


def test_damaged_and_missing_files_name_the_file(tiny, tmp_path):
    import torch
    from safetensors.numpy import save_file

    _, _, _, hub_sd = tiny
    save_file(hub_sd, str(tmp_path / "w.safetensors"))
    torch.save({k: torch.from_numpy(v) for k, v in hub_sd.items()}, tmp_path / "w.pth")
    for name in ("w.safetensors", "w.pth"):
        data = (tmp_path / name).read_bytes()
        (tmp_path / f"cut_{name}").write_bytes(data[: len(data) // 3])
        with pytest.raises(FileFormatError, match=f"cut_{name}"):
            convert.load_state_dict(tmp_path / f"cut_{name}")
    with pytest.raises(FileFormatError, match="nope.pth.*does not exist"):
        convert.load_state_dict(tmp_path / "nope.pth")
    (tmp_path / "w.onnx").write_bytes(b"x")
    with pytest.raises(FileFormatError, match="unknown extension"):
        convert.load_state_dict(tmp_path / "w.onnx")
    torch.save([1, 2, 3], tmp_path / "list.pth")
    with pytest.raises(FileFormatError, match="list.pth.*state dict"):
        convert.load_state_dict(tmp_path / "list.pth")


def test_torch_missing_gives_install_hint(tmp_path, monkeypatch):
    import builtins

    (tmp_path / "w.pth").write_bytes(b"\x80\x02}q\x00.")
    real_import = builtins.__import__

    def no_torch(name, *a, **k):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("No module named 'torch'")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_torch)
    with pytest.raises(FileFormatError, match="pip install torch"):
        convert.load_state_dict(tmp_path / "w.pth")


def test_strictness_lists_every_problem_at_once(tiny):
    _, cfg, _, hub_sd = tiny
    sd = dict(hub_sd)
    del sd["blocks.1.ls2.gamma"]
    del sd["norm.bias"]
    sd["blocks.0.attn.proj.weight"] = sd["blocks.0.attn.proj.weight"][:, :-1]
    sd["blocks.0.attn.extra.weight"] = np.zeros(3, np.float32)
    sd["head.weight"] = np.zeros(3, np.float32)
    with pytest.raises(FileFormatError) as err:
        convert.convert_state_dict(sd, cfg)
    msg = str(err.value)
    for key in ("blocks.1.ls2.gamma", "norm.bias", "blocks.0.attn.proj.weight: (64, 63) (expected (64, 64))",
                "blocks.0.attn.extra.weight", "head.weight"):
        assert key in msg, (key, msg)
    assert "missing 2" in msg and "wrong shape 1" in msg and "unknown 2" in msg
    # The same holds through a file, and the error names it.
    bad = {k: v for k, v in hub_sd.items() if k != "cls_token"}
    with pytest.raises(FileFormatError, match="missing 1: cls_token"):
        convert.convert_state_dict(bad, cfg)


def test_ignored_keys_and_prefixes(tiny):
    _, cfg, hf_sd, hub_sd = tiny
    ref = convert.convert_state_dict(hub_sd, cfg)[1]
    # Dinov2ForImageClassification: "dinov2." prefix plus a classifier head, both fine.
    wrapped = {f"dinov2.{k}": v for k, v in hf_sd.items()} | {"classifier.weight": np.zeros((10, 128), np.float32)}
    _assert_same(convert.convert_state_dict(wrapped, cfg)[1], ref)
    # mask_token is optional (unused at inference).
    _assert_same(convert.convert_state_dict({k: v for k, v in hub_sd.items() if k != "mask_token"}, cfg)[1], ref)
    # Chunked hub training layout: blocks.<chunk>.<global index>.
    chunked = {(k.replace("blocks.", "blocks.0.", 1) if k.startswith("blocks.") else k): v for k, v in hub_sd.items()}
    _assert_same(convert.convert_state_dict(chunked, cfg)[1], ref)
    with pytest.raises(FileFormatError, match="not a DINOv2 state dict"):
        convert.convert_state_dict({"conv1.weight": np.zeros(3)})


def _zeros_like_official(variant: str, source: str) -> dict[str, np.ndarray]:
    """An all-zero state dict with an official variant's key names and shapes (calloc: cheap)."""
    cfg = dinov2.config_for(variant)
    d, h, r = cfg.embed_dim, cfg.ffn_hidden, cfg.num_register_tokens
    z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
    sd = {"cls_token": z(1, 1, d), "pos_embed": z(1, 1 + 37 * 37, d), "mask_token": z(1, d),
          "patch_embed.proj.weight": z(d, 3, 14, 14), "patch_embed.proj.bias": z(d),
          "norm.weight": z(d), "norm.bias": z(d)}
    if r:
        sd["register_tokens"] = z(1, r, d)
    for i in range(cfg.depth):
        b = f"blocks.{i}"
        sd |= {f"{b}.norm1.weight": z(d), f"{b}.norm1.bias": z(d), f"{b}.attn.qkv.weight": z(3 * d, d),
               f"{b}.attn.qkv.bias": z(3 * d), f"{b}.attn.proj.weight": z(d, d), f"{b}.attn.proj.bias": z(d),
               f"{b}.ls1.gamma": z(d), f"{b}.norm2.weight": z(d), f"{b}.norm2.bias": z(d),
               f"{b}.ls2.gamma": z(d), f"{b}.mlp.fc1.weight": z(h, d), f"{b}.mlp.fc1.bias": z(h),
               f"{b}.mlp.fc2.weight": z(d, h), f"{b}.mlp.fc2.bias": z(d)}
    if source == convert.HF:
        sd = {("embeddings." if k in ("cls_token", "mask_token", "register_tokens") else "") + k: v for k, v in sd.items()}
        sd["embeddings.position_embeddings"] = sd.pop("pos_embed")
        for i in range(cfg.depth):
            for leaf in ("weight", "bias"):
                q, k_, v = np.split(sd.pop(f"blocks.{i}.attn.qkv.{leaf}"), 3)
                sd |= {f"blocks.{i}.attention.q_proj.{leaf}": q, f"blocks.{i}.attention.k_proj.{leaf}": k_,
                       f"blocks.{i}.attention.v_proj.{leaf}": v}
        renames = [
            (r"^patch_embed\.proj\.", "embeddings.patch_embeddings.projection."),
            (r"^norm\.", "layernorm."),
            (r"\.attn\.proj\.", ".attention.o_proj."),
            (r"\.ls(\d)\.gamma$", r".layer_scale\1.lambda1"),
            (r"^blocks\.", "encoder.layer."),
        ]
        for a, b in renames:
            sd = {re.sub(a, b, k): v for k, v in sd.items()}
    return sd


@pytest.mark.parametrize("variant", ["dinov2_vits14", "dinov2_vits14_reg"])
@pytest.mark.parametrize("source", [convert.HUB, convert.HF])
def test_infers_official_variant_and_policy(variant, source):
    sd = _zeros_like_official(variant, source)
    cfg, params = convert.convert_state_dict(sd)
    expected = {(convert.HUB, False): Interpolation.SCALE_OFFSET, (convert.HUB, True): Interpolation.SIZE_ANTIALIAS,
                (convert.HF, False): Interpolation.SIZE, (convert.HF, True): Interpolation.SIZE_ANTIALIAS}
    assert cfg == dataclasses.replace(dinov2.config_for(variant), interpolation=expected[source, "_reg" in variant])
    assert params["blocks"][11]["mlp"]["fc2"]["kernel"].value.shape == (1536, 384)
    # Naming the variant gives the same; naming another one is refused.
    assert convert.convert_state_dict(sd, variant)[0] == cfg
    with pytest.raises(MismatchError, match="not dinov2_vitb14"):
        convert.convert_state_dict(sd, "dinov2_vitb14")
    other = "dinov2_vits14" if variant.endswith("_reg") else "dinov2_vits14_reg"
    with pytest.raises(MismatchError, match=other):
        convert.convert_state_dict(sd, other)
