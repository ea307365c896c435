"""DinoV2Featurizer against transformers, retracing, user jit; interpolation matrices vs PyTorch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_dinov2_torchref import hf_forward, hf_model, hf_state_dict

from vimex_jax.backbone import convert, dinov2
from vimex_jax.backbone.interpolate import Interpolation, axis_matrix, grid_matrices
from vimex_jax.errors import InputError
from vimex_jax.features.base import Descriptors
from vimex_jax.features.dinov2 import DinoV2Featurizer
from vimex_jax.features.preprocess import IMAGENET_MEAN, IMAGENET_STD


@pytest.fixture(autouse=True)
def _highest_precision():
    with jax.default_matmul_precision("highest"):
        yield


@pytest.fixture(scope="module")
def tiny():
    model = hf_model(registers=4)
    c = model.config
    cfg = dinov2.DinoV2Config(variant="tiny_reg", embed_dim=c.hidden_size, depth=c.num_hidden_layers,
                              num_heads=c.num_attention_heads, num_register_tokens=4, pos_grid=16)
    cfg, params = convert.convert_state_dict(hf_state_dict(model), cfg)
    return model, cfg, params


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def test_descriptors_are_normalised_transformers_tokens(tiny):
    model, cfg, params = tiny
    feat = DinoV2Featurizer(cfg, params, image_size=196)
    crops = np.random.default_rng(0).random((2, 196, 196, 3)).astype(np.float32)
    ref, _ = hf_forward(model, ((crops - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD)).astype(np.float32))
    d = feat(crops)
    assert isinstance(d, Descriptors) and d.spatial.shape == (2, 14, 14, 64)
    np.testing.assert_allclose(d.glb, _unit(ref[:, 0]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(d.spatial).reshape(2, 196, 64), _unit(ref[:, 5:]), atol=1e-5)
    ident = feat.identity()
    assert ident == {"name": "tiny_reg", "dim": 64, "patch_size": 14, "stride": 14, "image_size": 196, "grid": [14, 14]}


def test_stride_sets_the_grid_and_no_retrace(tiny):
    _, cfg, params = tiny
    feat = DinoV2Featurizer(cfg, params, stride=7, image_size=112)
    assert feat.grid == (15, 15) and feat.identity()["stride"] == 7
    rng = np.random.default_rng(1)
    a = feat(rng.random((3, 112, 112, 3)))
    b = feat(rng.random((3, 112, 112, 3)))
    assert a.spatial.shape == (3, 15, 15, 64)
    assert not np.allclose(a.glb, b.glb)
    assert feat._jit_apply._cache_size() == 1  # the second batch of the same shape reused the trace
    with pytest.raises(InputError, match=r"\(B, 112, 112, 3\)"):
        feat(np.zeros((3, 96, 96, 3)))


def test_apply_inside_user_jit_and_vmap(tiny):
    _, cfg, params = tiny
    feat = DinoV2Featurizer(cfg, params, image_size=98)
    crops = jnp.asarray(np.random.default_rng(2).random((4, 98, 98, 3)), jnp.float32)
    traces = []

    @jax.jit
    def user(p, x):
        traces.append(1)
        d = feat.apply(p, x)
        return jnp.einsum("bd,cd->bc", d.glb, d.glb)

    sim = user(feat.params, crops)
    user(feat.params, crops + 0.01)
    assert len(traces) == 1
    np.testing.assert_allclose(np.diag(sim), 1.0, atol=1e-5)
    per_crop = jax.jit(jax.vmap(lambda c: feat.apply(feat.params, c[None]).glb[0]))(crops)
    np.testing.assert_allclose(per_crop, feat(crops).glb, atol=1e-5)


def test_bf16_featurizer(tiny):
    _, cfg, params = tiny
    crops = np.random.default_rng(3).random((2, 112, 112, 3)).astype(np.float32)
    f32 = DinoV2Featurizer(cfg, params, image_size=112)(crops)
    b16 = DinoV2Featurizer(cfg, params, image_size=112, dtype="bfloat16")(crops)
    assert b16.spatial.dtype == jnp.float32
    cos = np.sum(np.asarray(f32.spatial) * np.asarray(b16.spatial), -1)
    assert cos.min() >= 0.999
    with pytest.raises(InputError, match="dtype"):
        DinoV2Featurizer(cfg, params, dtype="float16")
    with pytest.raises(InputError, match="unknown DINOv2 variant"):
        DinoV2Featurizer("dinov3", params)


# -- interpolation matrices ---------------------------------------------------------------------
@pytest.mark.parametrize("policy", list(Interpolation))
def test_axis_matrices_match_torch_interpolate(policy):
    import torch
    import torch.nn.functional as F

    rng = np.random.default_rng(0)
    for m, g in [(37, 16), (37, 32), (37, 64), (16, 32), (16, 23), (16, 9), (4, 7), (3, 1), (37, 100)]:
        x = torch.from_numpy(rng.standard_normal((1, 2, m, m)).astype(np.float32))
        if policy is Interpolation.SCALE_OFFSET:
            ref = F.interpolate(x, scale_factor=((g + 0.1) / m, (g + 0.1) / m), mode="bicubic")
        else:
            ref = F.interpolate(x, size=(g, g), mode="bicubic", antialias=policy is Interpolation.SIZE_ANTIALIAS)
        a = axis_matrix(m, g, policy)
        ours = np.einsum("ai,bj,cij->cab", a, a, x[0].numpy())
        np.testing.assert_allclose(ours, ref[0].numpy(), atol=2e-5, err_msg=f"{m}->{g}")


def test_grid_matrices_skip_rule_and_cache():
    assert grid_matrices(16, (16, 16), (224, 224), Interpolation.SCALE_OFFSET) is None
    # Same grid but a non-square image (224 x 230): PyTorch interpolates, and +0.1 is not identity.
    rows, cols = grid_matrices(16, (16, 16), (224, 230), Interpolation.SCALE_OFFSET)
    assert np.abs(rows - np.eye(16)).max() > 1e-3
    rows, cols = grid_matrices(16, (16, 16), (224, 230), Interpolation.SIZE_ANTIALIAS)
    np.testing.assert_allclose(rows, np.eye(16), atol=1e-6)
    assert axis_matrix(37, 16, Interpolation.SIZE) is axis_matrix(37, 16, Interpolation.SIZE)
    with pytest.raises(InputError):
        axis_matrix(0, 16, Interpolation.SIZE)


def test_cpu_compiler_options_keep_nans_in_their_image(tiny):
    _, cfg, params = tiny
    feat = DinoV2Featurizer(cfg, params, image_size=112)
    assert dinov2.compiler_options("gpu") is None
    assert feat.compiler_options == dinov2.compiler_options()
    crops = np.random.default_rng(2).random((2, 112, 112, 3)).astype(np.float32)
    crops[1, 50, 60, 0] = np.nan
    d = feat(crops)
    # A NaN pixel reaches every token of its image through attention, whatever the fast max does,
    # and no token of the other image.
    assert np.isnan(np.asarray(d.spatial[1])).all() and np.isnan(np.asarray(d.glb[1])).all()
    assert np.isfinite(np.asarray(d.spatial[0])).all() and np.isfinite(np.asarray(d.glb[0])).all()
    plain = jax.jit(feat.apply)(feat.params, jnp.asarray(crops[:1]))
    np.testing.assert_allclose(d.spatial[0], plain.spatial[0], atol=1e-6)
