"""PyTorch references for the DINOv2 port, and checks that the references themselves are right.

Other DINOv2 test modules import the helpers from here. Everything is built from random weights:
transformers' ``Dinov2Model`` / ``Dinov2WithRegistersModel`` at any size, their state dicts renamed
into the official torch-hub key names, and a torch-hub style forward pass (strided patch
convolution, ``F.interpolate`` of the position embeddings under each hub policy, the same blocks).
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from vimex_jax.backbone.interpolate import INTERPOLATE_OFFSET, Interpolation


def import_transformers():
    """transformers, imported so that this repository's top-level ``kernels/`` package does not
    shadow the PyPI ``kernels`` package transformers probes for (it would fail to import)."""
    if "transformers.integrations.hub_kernels" not in sys.modules:
        saved = sys.modules.get("kernels", None)
        had = "kernels" in sys.modules
        sys.modules["kernels"] = None  # find_spec() then reports "not installed"
        try:
            import transformers.integrations.hub_kernels  # noqa: F401
            import transformers.models.dinov2.modeling_dinov2  # noqa: F401
            import transformers.models.dinov2_with_registers.modeling_dinov2_with_registers  # noqa: F401
        finally:
            if had:
                sys.modules["kernels"] = saved
            else:
                del sys.modules["kernels"]
    import transformers

    return transformers


def hf_model(
    *,
    dim=64,
    depth=2,
    heads=4,
    registers=0,
    swiglu=False,
    image_size=224,
    seed=0,
):
    """A random transformers DINOv2 (fp32, eval) with LayerScale ≠ 1 and every parameter perturbed."""
    import torch

    tf = import_transformers()
    kwargs = dict(
        hidden_size=dim,
        num_hidden_layers=depth,
        num_attention_heads=heads,
        image_size=image_size,
        patch_size=14,
        layerscale_value=0.5,
        use_swiglu_ffn=swiglu,
    )
    torch.manual_seed(seed)
    if registers:
        model = tf.Dinov2WithRegistersModel(tf.Dinov2WithRegistersConfig(num_register_tokens=registers, **kwargs))
    else:
        model = tf.Dinov2Model(tf.Dinov2Config(**kwargs))
    with torch.no_grad():
        for name, p in model.named_parameters():
            # Zero biases, unit norms and constant LayerScales would hide transposed or swapped tensors.
            p.add_(0.05 * torch.randn_like(p) if "lambda" not in name else 0.3 * torch.randn_like(p))
    return model.eval().float()


def hf_state_dict(model) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in model.state_dict().items()}


def hf_to_hub(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """transformers 5 in-memory key names → official torch-hub key names (fusing q|k|v and gate|up)."""
    out: dict[str, np.ndarray] = {}
    simple = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.register_tokens": "register_tokens",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    layer_map = {
        "norm1": "norm1",
        "norm2": "norm2",
        "attention.o_proj": "attn.proj",
        "mlp.fc1": "mlp.fc1",
        "mlp.fc2": "mlp.fc2",
        "mlp.down_proj": "mlp.w3",
    }
    for k, v in sd.items():
        if k in simple:
            out[simple[k]] = v
            continue
        parts = k.split(".")
        assert parts[:2] == ["encoder", "layer"], k
        i, rest = parts[2], ".".join(parts[3:])
        b = f"blocks.{i}"
        mod, leaf = rest.rsplit(".", 1)
        if mod in layer_map:
            out[f"{b}.{layer_map[mod]}.{leaf}"] = v
        elif rest == "layer_scale1.lambda1":
            out[f"{b}.ls1.gamma"] = v
        elif rest == "layer_scale2.lambda1":
            out[f"{b}.ls2.gamma"] = v
        elif mod == "attention.q_proj":
            out[f"{b}.attn.qkv.{leaf}"] = np.concatenate(
                [v, sd[f"encoder.layer.{i}.attention.k_proj.{leaf}"], sd[f"encoder.layer.{i}.attention.v_proj.{leaf}"]]
            )
        elif mod == "mlp.gate_proj":
            out[f"{b}.mlp.w12.{leaf}"] = np.concatenate([v, sd[f"encoder.layer.{i}.mlp.up_proj.{leaf}"]])
        elif mod in ("attention.k_proj", "attention.v_proj", "mlp.up_proj"):
            continue
        else:
            raise AssertionError(f"unmapped key {k}")
    return out


def hub_reference(model, hub_sd, images_nhwc: np.ndarray, *, stride: int, policy: Interpolation):
    """The torch-hub forward pass in PyTorch: strided conv, interpolated pos_embed, blocks, norm.

    Uses the hub-named weights for the embedding (so the renaming is exercised) and the
    transformers blocks (the same computation as the hub's). Returns (B, T, D) normed tokens.
    """
    import torch
    import torch.nn.functional as F

    t = {k: torch.from_numpy(v) for k, v in hub_sd.items()}
    x = torch.from_numpy(np.ascontiguousarray(images_nhwc.transpose(0, 3, 1, 2)))
    _, _, h, w = x.shape
    with torch.no_grad():
        tokens = F.conv2d(x, t["patch_embed.proj.weight"], t["patch_embed.proj.bias"], stride=stride)
        gh, gw = tokens.shape[-2:]
        tokens = tokens.flatten(2).transpose(1, 2)
        pos = t["pos_embed"]
        n = pos.shape[1] - 1
        m = int(round(n**0.5))
        if not (gh * gw == n and h == w):
            grid = pos[:, 1:].reshape(1, m, m, -1).permute(0, 3, 1, 2)
            if policy is Interpolation.SCALE_OFFSET:
                kw = dict(scale_factor=((gh + INTERPOLATE_OFFSET) / m, (gw + INTERPOLATE_OFFSET) / m))
            else:
                kw = dict(size=(gh, gw))
            grid = F.interpolate(grid, mode="bicubic", antialias=policy is Interpolation.SIZE_ANTIALIAS, **kw)
            assert grid.shape[-2:] == (gh, gw)
            pos = torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)], dim=1)
        x = torch.cat([t["cls_token"].expand(x.shape[0], -1, -1), tokens], dim=1) + pos
        if "register_tokens" in t:
            x = torch.cat([x[:, :1], t["register_tokens"].expand(x.shape[0], -1, -1), x[:, 1:]], dim=1)
        for layer in model.encoder.layer:
            x = layer(x)
        return model.layernorm(x).numpy()


def hf_forward(model, images_nhwc: np.ndarray):
    """transformers' own forward: (normed tokens (B, T, D), hidden states tuple, one per block + input)."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(images_nhwc.transpose(0, 3, 1, 2)))
    with torch.no_grad():
        out = model(pixel_values=x, output_hidden_states=True)
    return out.last_hidden_state.numpy(), tuple(h.numpy() for h in out.hidden_states)


# -- the references checked against transformers and against each other --------------------------
@pytest.mark.parametrize("registers", [0, 4])
@pytest.mark.parametrize("hw", [(224, 224), (168, 252)])
def test_hub_reference_equals_transformers_at_stride_14(registers, hw):
    model = hf_model(registers=registers)
    hub_sd = hf_to_hub(hf_state_dict(model))
    images = np.random.default_rng(1).standard_normal((2, *hw, 3)).astype(np.float32)
    ref, _ = hf_forward(model, images)
    policy = Interpolation.SIZE_ANTIALIAS if registers else Interpolation.SIZE
    ours = hub_reference(model, hub_sd, images, stride=14, policy=policy)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    if hw[0] != hw[1]:
        # The +0.1 scale-factor policy really resamples differently (else the hub tests prove nothing).
        other = hub_reference(model, hub_sd, images, stride=14, policy=Interpolation.SCALE_OFFSET)
        assert np.abs(other - ref).max() > 1e-3


def test_hf_to_hub_renaming_is_complete():
    model = hf_model(registers=4, swiglu=True)
    hub = hf_to_hub(hf_state_dict(model))
    assert hub["blocks.1.attn.qkv.weight"].shape == (3 * 64, 64)
    hidden = (int(64 * 4 * 2 / 3) + 7) // 8 * 8
    assert hub["blocks.0.mlp.w12.weight"].shape == (2 * hidden, 64)
    assert sorted(k for k in hub if not k.startswith("blocks.")) == sorted(
        ["cls_token", "mask_token", "pos_embed", "register_tokens", "patch_embed.proj.weight",
         "patch_embed.proj.bias", "norm.weight", "norm.bias"]
    )
