"""The Flax DINOv2 against transformers' PyTorch models, and the torch-hub policies and strides
against a PyTorch reference, all with random weights converted through our converter."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_dinov2_torchref import hf_forward, hf_model, hf_state_dict, hf_to_hub, hub_reference

from vimex_jax.backbone import convert, dinov2
from vimex_jax.backbone.interpolate import Interpolation
from vimex_jax.errors import InputError

ATOL = 1e-4


@pytest.fixture(autouse=True)
def _highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


def _tiny_config(model, **overrides) -> dinov2.DinoV2Config:
    c = model.config
    cfg = dinov2.DinoV2Config(
        variant="tiny",
        embed_dim=c.hidden_size,
        depth=c.num_hidden_layers,
        num_heads=c.num_attention_heads,
        num_register_tokens=getattr(c, "num_register_tokens", 0),
        ffn="swiglu" if c.use_swiglu_ffn else "mlp",
        pos_grid=c.image_size // 14,
    )
    return dataclasses.replace(cfg, **overrides)


def _ours(cfg, params, images, **kw):
    return jax.jit(lambda p, x: dinov2.apply(cfg, p, x, **kw))(params, jnp.asarray(images))


def _tokens(out: dinov2.DinoV2Output) -> np.ndarray:
    b, h, w, d = out.patches.shape
    return np.concatenate([out.cls[:, None], out.registers, np.asarray(out.patches).reshape(b, h * w, d)], axis=1)


def _images(b, h, w, seed=0):
    return np.random.default_rng(seed).standard_normal((b, h, w, 3)).astype(np.float32)


# -- transformers parity ------------------------------------------------------------------------
@pytest.mark.parametrize(
    "registers,swiglu",
    # plain and both features together by default; each feature alone with -m slow.
    [(0, False), pytest.param(4, False, marks=pytest.mark.slow), pytest.param(0, True, marks=pytest.mark.slow), (4, True)],
    ids=["plain", "registers", "swiglu", "swiglu+registers"],
)
def test_matches_transformers_tiny(registers, swiglu):
    model = hf_model(registers=registers, swiglu=swiglu)
    cfg, params = convert.convert_state_dict(hf_state_dict(model), _tiny_config(model))
    assert cfg.interpolation is (Interpolation.SIZE_ANTIALIAS if registers else Interpolation.SIZE)
    # 224 is the stored grid (no interpolation), 448 upsamples, 168x252 is non-square.
    for hw in [(224, 224), (448, 448), (168, 252)]:
        images = _images(2, *hw)
        ref, _ = hf_forward(model, images)
        out = _ours(cfg, params, images)
        assert out.patches.shape == (2, hw[0] // 14, hw[1] // 14, 64)
        assert out.registers.shape == (2, registers, 64)
        np.testing.assert_allclose(out.cls, ref[:, 0], atol=ATOL, err_msg=f"CLS at {hw}")
        np.testing.assert_allclose(_tokens(out), ref, atol=ATOL, err_msg=f"tokens at {hw}")


def test_block_by_block_against_hidden_states():
    model = hf_model(depth=3, registers=4)
    cfg, params = convert.convert_state_dict(hf_state_dict(model), _tiny_config(model))
    images = _images(2, 196, 238)
    _, hidden = hf_forward(model, images)
    out = _ours(cfg, params, images, intermediate=(0, 1, 2))
    assert len(out.intermediates) == 3
    for i, (ours, ref) in enumerate(zip(out.intermediates, hidden[1:])):
        np.testing.assert_allclose(ours, ref, atol=ATOL, err_msg=f"block {i}")
    # Order of the request is the order returned, and asking for a subset gives the same tensors.
    sub = _ours(cfg, params, images, intermediate=(2, 0))
    np.testing.assert_allclose(sub.intermediates[0], hidden[3], atol=ATOL)
    np.testing.assert_allclose(sub.intermediates[1], hidden[1], atol=ATOL)


@pytest.mark.slow
@pytest.mark.parametrize("registers", [0, 4])
def test_matches_transformers_full_vits14(registers):
    model = hf_model(dim=384, depth=12, heads=6, registers=registers, image_size=518)
    cfg, params = convert.convert_state_dict(hf_state_dict(model))
    assert cfg.variant == ("dinov2_vits14_reg" if registers else "dinov2_vits14")
    assert (cfg.num_heads, cfg.pos_grid) == (6, 37)
    for hw in [(224, 224), (224, 294)]:
        images = _images(2, *hw)
        ref, _ = hf_forward(model, images)
        out = _ours(cfg, params, images)
        np.testing.assert_allclose(out.cls, ref[:, 0], atol=ATOL)
        np.testing.assert_allclose(_tokens(out), ref, atol=ATOL)


# -- torch-hub policies and strides ------------------------------------------------------------
@pytest.mark.parametrize("registers", [0, 4], ids=["hub_plain", "hub_reg"])
def test_hub_checkpoint_policies_and_strides(registers):
    model = hf_model(registers=registers, swiglu=registers == 0)
    hub_sd = hf_to_hub(hf_state_dict(model))
    cfg, params = convert.convert_state_dict(hub_sd, _tiny_config(model))
    # The hub file decides the policy: +0.1 scale factor for plain models, size + antialias for _reg.
    policy = Interpolation.SIZE_ANTIALIAS if registers else Interpolation.SCALE_OFFSET
    assert cfg.interpolation is policy
    for stride, hw in [(14, (224, 224)), (14, (182, 280)), (7, (224, 224)), (7, (161, 203))]:
        images = _images(2, *hw, seed=stride)
        ref = hub_reference(model, hub_sd, images, stride=stride, policy=policy)
        out = _ours(cfg, params, images, stride=stride)
        g = (1 + (hw[0] - 14) // stride, 1 + (hw[1] - 14) // stride)
        assert out.patches.shape[1:3] == g
        np.testing.assert_allclose(_tokens(out), ref, atol=ATOL, err_msg=f"stride {stride} at {hw}")


def test_policy_override_follows_reference():
    model = hf_model()
    hub_sd = hf_to_hub(hf_state_dict(model))
    images = _images(1, 154, 210)
    outs = {}
    for policy in Interpolation:
        cfg, params = convert.convert_state_dict(hub_sd, _tiny_config(model), interpolation=policy)
        assert cfg.interpolation is policy
        ref = hub_reference(model, hub_sd, images, stride=14, policy=policy)
        outs[policy] = _tokens(_ours(cfg, params, images))
        np.testing.assert_allclose(outs[policy], ref, atol=ATOL, err_msg=str(policy))
    assert np.abs(outs[Interpolation.SIZE] - outs[Interpolation.SCALE_OFFSET]).max() > 1e-3


# -- bf16, validation ---------------------------------------------------------------------------
def test_bf16_close_to_fp32():
    cfg = dinov2.DinoV2Config(variant="small4", embed_dim=384, depth=4, num_heads=6, pos_grid=16)
    params = dinov2.init_params(cfg, jax.random.key(0))
    images = _images(2, 224, 224)
    f32 = _ours(cfg, params, images)
    b16 = _ours(cfg, params, images, dtype=jnp.bfloat16)
    assert b16.patches.dtype == jnp.float32
    a, b = np.asarray(f32.patches).reshape(-1, 384), np.asarray(b16.patches).reshape(-1, 384)
    cos = np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    assert cos.min() >= 0.999, cos.min()
    assert np.abs(a - b).max() > 0  # it really ran in another precision


def test_input_validation():
    cfg = dinov2.DinoV2Config(variant="t", embed_dim=32, depth=1, num_heads=2, pos_grid=4)
    params = dinov2.init_params(cfg, jax.random.key(0))
    with pytest.raises(InputError, match="smaller than the 14-pixel patch"):
        dinov2.apply(cfg, params, jnp.zeros((1, 10, 28, 3)))
    with pytest.raises(InputError, match=r"\(B, H, W, 3\)"):
        dinov2.apply(cfg, params, jnp.zeros((1, 28, 28)))
    with pytest.raises(InputError, match="stride"):
        dinov2.apply(cfg, params, jnp.zeros((1, 28, 28, 3)), stride=0)
    with pytest.raises(InputError, match=r"\[0, 1\)"):
        dinov2.apply(cfg, params, jnp.zeros((1, 28, 28, 3)), intermediate=(1,))


# -- variants -----------------------------------------------------------------------------------
def test_config_for_all_official_variants():
    expected = {"s": (384, 12, 6, "mlp", 1536), "b": (768, 12, 12, "mlp", 3072),
                "l": (1024, 24, 16, "mlp", 4096), "g": (1536, 40, 24, "swiglu", 4096)}
    assert len(dinov2.VARIANTS) == 8
    for size, (d, depth, heads, ffn, hidden) in expected.items():
        for reg in ("", "_reg"):
            c = dinov2.config_for(f"dinov2_vit{size}14{reg}")
            assert (c.embed_dim, c.depth, c.num_heads, c.ffn, c.ffn_hidden) == (d, depth, heads, ffn, hidden)
            assert c.num_register_tokens == (4 if reg else 0)
            assert c.interpolation is (Interpolation.SIZE_ANTIALIAS if reg else Interpolation.SCALE_OFFSET)
            assert (c.layer_norm_eps, c.pos_grid, c.patch_size) == (1e-6, 37, 14)
    c = dinov2.config_for("dinov2_vitb14", interpolation="size")
    assert c.interpolation is Interpolation.SIZE
    with pytest.raises(InputError, match="dinov2_vitg14_reg"):
        dinov2.config_for("vit_b16")


def test_vitg_param_shapes():
    state = dinov2.abstract_params(dinov2.config_for("dinov2_vitg14_reg"))
    block = state["blocks"][39]
    assert block["mlp"]["w12"]["kernel"].value.shape == (1536, 8192)
    assert block["mlp"]["w3"]["kernel"].value.shape == (4096, 1536)
    assert state["register_tokens"].value.shape == (1, 4, 1536)
    assert state["pos_embed"].value.shape == (1, 1 + 37 * 37, 1536)
