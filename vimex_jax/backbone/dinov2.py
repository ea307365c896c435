"""DINOv2 (Oquab et al., 2023) in Flax NNX: the descriptor backbone of paper section 3.

Parameter names mirror the official torch-hub checkpoint (``patch_embed.proj``, ``blocks.N.attn.qkv``,
``blocks.N.ls1.gamma``, ``norm`` ...), so the converter in :mod:`vimex_jax.backbone.convert` is a
plain table. Differences from a textbook ViT that matter for parity with PyTorch: LayerNorm eps
1e-6, exact (erf) GELU, LayerScale, the fused SwiGLU of ViT-g, and position embeddings resampled
exactly as the checkpoint's PyTorch model does (:mod:`vimex_jax.backbone.interpolate`).

Section 3 asks for an adjustable spatial-descriptor density: the 14-pixel patch embedding can run
with any stride ``s``, giving ``1 + (H - 14) // s`` patches along a side; the position embeddings
are interpolated to that grid.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float

from vimex_jax.backbone.interpolate import Interpolation, grid_matrices
from vimex_jax.errors import InputError

# (embed_dim, depth, num_heads, ffn) of the official backbones, by torch-hub architecture name.
_ARCHS = {
    "vits14": (384, 12, 6, "mlp"),
    "vitb14": (768, 12, 12, "mlp"),
    "vitl14": (1024, 24, 16, "mlp"),
    "vitg14": (1536, 40, 24, "swiglu"),
}
_VARIANT_RE = re.compile(r"^dinov2_(vit[sblg]14)(_reg)?$")
VARIANTS = tuple(f"dinov2_{a}{r}" for a in _ARCHS for r in ("", "_reg"))
OFFICIAL_POS_GRID = 37  # the official checkpoints were trained at 518 = 37 * 14 pixels
NUM_OFFICIAL_REGISTERS = 4


@dataclasses.dataclass(frozen=True)
class DinoV2Config:
    """Architecture of a DINOv2 backbone. Every field is static (they all fix shapes or code).

    variant:             torch-hub name (``dinov2_vitb14_reg``) or a free name for custom sizes.
    embed_dim, depth, num_heads: transformer width, number of blocks, attention heads.
    num_register_tokens: 0, or 4 for the ``_reg`` models (Darcet et al., 2024).
    ffn:                 ``"mlp"`` (fc1 → GELU → fc2) or ``"swiglu"`` (ViT-g's fused SwiGLU).
    mlp_ratio:           FFN width factor; see :attr:`ffn_hidden` for the SwiGLU rounding.
    patch_size:          kernel of the patch embedding, in pixels.
    pos_grid:            side M of the stored M x M position-embedding grid.
    interpolation:       how the checkpoint's PyTorch model resamples position embeddings.
    layer_norm_eps:      1e-6 in every official model.
    layerscale_init:     LayerScale value for :func:`init_params` (checkpoints carry their own).
    """

    variant: str
    embed_dim: int
    depth: int
    num_heads: int
    num_register_tokens: int = 0
    ffn: str = "mlp"
    mlp_ratio: float = 4.0
    patch_size: int = 14
    pos_grid: int = OFFICIAL_POS_GRID
    interpolation: Interpolation = Interpolation.SCALE_OFFSET
    layer_norm_eps: float = 1e-6
    layerscale_init: float = 1.0

    def __post_init__(self):
        if self.ffn not in ("mlp", "swiglu"):
            raise InputError(f"DinoV2Config.ffn must be 'mlp' or 'swiglu', got {self.ffn!r}")
        if self.embed_dim % self.num_heads:
            raise InputError(f"embed_dim {self.embed_dim} is not divisible by num_heads {self.num_heads}")
        object.__setattr__(self, "interpolation", Interpolation(self.interpolation))

    @property
    def ffn_hidden(self) -> int:
        """FFN hidden width as DINOv2 computes it (SwiGLU: 2/3 of the MLP's, rounded up to 8)."""
        hidden = int(self.embed_dim * self.mlp_ratio)
        if self.ffn == "swiglu":
            hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
        return hidden

    @property
    def head_dim(self) -> int:
        return self.embed_dim // self.num_heads


def config_for(variant: str, *, interpolation: Interpolation | str | None = None) -> DinoV2Config:
    """Decode a torch-hub variant name (``dinov2_vits14``, ``dinov2_vitg14_reg`` ...) to a config.

    The interpolation policy defaults to the torch-hub model of that name (``scale_factor`` with the
    +0.1 offset for plain models, ``size`` with antialias for ``_reg``); pass ``interpolation`` for
    checkpoints from elsewhere (the converter does this from the file). Raises InputError for an
    unknown name, listing the known ones.
    """
    m = _VARIANT_RE.match(variant) if isinstance(variant, str) else None
    if m is None:
        raise InputError(f"unknown DINOv2 variant {variant!r}; known: {', '.join(VARIANTS)}")
    embed_dim, depth, num_heads, ffn = _ARCHS[m.group(1)]
    registers = NUM_OFFICIAL_REGISTERS if m.group(2) else 0
    if interpolation is None:
        interpolation = Interpolation.SIZE_ANTIALIAS if registers else Interpolation.SCALE_OFFSET
    return DinoV2Config(
        variant=variant,
        embed_dim=embed_dim,
        depth=depth,
        num_heads=num_heads,
        num_register_tokens=registers,
        ffn=ffn,
        interpolation=Interpolation(interpolation),
    )


class DinoV2Output(NamedTuple):
    """What the backbone returns for a batch of B images.

    cls:           (B, D) CLS token after the final norm (the global descriptor, before L2).
    patches:       (B, h, w, D) patch tokens after the final norm, on the patch grid.
    registers:     (B, R, D) register tokens after the final norm (R = 0 for plain models).
    intermediates: outputs of the requested blocks, each (B, 1 + R + h*w, D), before the final
                   norm, tokens ordered [CLS, registers, patches] (as transformers' hidden_states).
    """

    cls: Float[Array, "B D"]
    patches: Float[Array, "B h w D"]
    registers: Float[Array, "B R D"]
    intermediates: tuple[Float[Array, "B T D"], ...]


def _trunc_normal(std: float):
    return nnx.initializers.truncated_normal(stddev=std)


class PatchProjection(nnx.Module):
    """A patch_size x patch_size convolution with an adjustable stride (paper section 3)."""

    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        p, d = cfg.patch_size, cfg.embed_dim
        self.patch_size = p
        self.kernel = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (p, p, 3, d)))
        self.bias = nnx.Param(jnp.zeros((d,)))

    def __call__(self, x: Float[Array, "B H W 3"], stride: int) -> Float[Array, "B h w D"]:
        p = self.patch_size
        kernel = self.kernel.value.astype(x.dtype)
        if stride == p:
            # Non-overlapping patches: a reshape and one matmul beat XLA's CPU convolution.
            b, h, w, c = x.shape
            gh, gw = h // p, w // p
            x = x[:, : gh * p, : gw * p].reshape(b, gh, p, gw, p, c).transpose(0, 1, 3, 2, 4, 5)
            y = x.reshape(b, gh, gw, p * p * c) @ kernel.reshape(p * p * c, -1)
        else:
            y = jax.lax.conv_general_dilated(
                x, kernel, (stride, stride), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
            )
        return y + self.bias.value.astype(x.dtype)


class PatchEmbed(nnx.Module):
    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        self.proj = PatchProjection(cfg, rngs=rngs)

    def __call__(self, x, stride: int):
        return self.proj(x, stride)


class LayerScale(nnx.Module):
    def __init__(self, dim: int, value: float):
        self.gamma = nnx.Param(jnp.full((dim,), value, jnp.float32))

    def __call__(self, x):
        return x * self.gamma.value.astype(x.dtype)


class LayerNorm(nnx.Module):
    """LayerNorm computed in float32 whatever the activation dtype (bf16 mode stays accurate)."""

    def __init__(self, dim: int, eps: float):
        self.eps = eps
        self.scale = nnx.Param(jnp.ones((dim,), jnp.float32))
        self.bias = nnx.Param(jnp.zeros((dim,), jnp.float32))

    def __call__(self, x, out_dtype=None):
        y = x.astype(jnp.float32)
        mean = jnp.mean(y, axis=-1, keepdims=True)
        y = y - mean
        var = jnp.mean(y * y, axis=-1, keepdims=True)
        y = y * jax.lax.rsqrt(var + self.eps)
        y = y * self.scale.value.astype(jnp.float32) + self.bias.value.astype(jnp.float32)
        return y.astype(out_dtype or x.dtype)


class Attention(nnx.Module):
    """Multi-head self-attention with the fused qkv projection of the hub checkpoints."""

    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        d = cfg.embed_dim
        self.num_heads = cfg.num_heads
        init = _trunc_normal(0.02)
        self.qkv = nnx.Linear(d, 3 * d, kernel_init=init, rngs=rngs)
        self.proj = nnx.Linear(d, d, kernel_init=init, rngs=rngs)

    def __call__(self, x: Float[Array, "B T D"]) -> Float[Array, "B T D"]:
        b, t, d = x.shape
        h = self.num_heads
        # Hub layout: qkv output columns are [q | k | v], each heads x head_dim. One copy puts the
        # heads before the tokens, so both attention products are plain batched matmuls.
        qkv = self.qkv(x).reshape(b, t, 3, h, d // h).transpose(2, 0, 3, 1, 4)
        q, k, v = qkv[0] * (d // h) ** -0.5, qkv[1], qkv[2]
        # Softmax in float32, normalised after the value product: the row sums come out of the
        # same matmul as a ones column of v, which saves two passes over the (T, T) weights.
        logits = jnp.einsum("bhtc,bhsc->bhts", q, k, preferred_element_type=jnp.float32)
        weights = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True)).astype(x.dtype)
        v1 = jnp.concatenate([v, jnp.ones((b, h, t, 1), v.dtype)], axis=-1)
        out = jnp.einsum("bhts,bhsc->bhtc", weights, v1, preferred_element_type=jnp.float32)
        out = (out[..., :-1] / out[..., -1:]).astype(x.dtype)
        return self.proj(out.transpose(0, 2, 1, 3).reshape(b, t, d))


def gelu(x):
    """Exact (erf) GELU, as ``torch.nn.GELU()``; ``erf`` runs about 3x faster than ``jax.nn.gelu``'s
    ``erfc`` form on XLA's CPU backend, with the same values to float32 rounding."""
    return 0.5 * x * (1.0 + jax.lax.erf(x * 0.7071067811865476))


class Mlp(nnx.Module):
    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        init = _trunc_normal(0.02)
        self.fc1 = nnx.Linear(cfg.embed_dim, cfg.ffn_hidden, kernel_init=init, rngs=rngs)
        self.fc2 = nnx.Linear(cfg.ffn_hidden, cfg.embed_dim, kernel_init=init, rngs=rngs)

    def __call__(self, x):
        return self.fc2(gelu(self.fc1(x)))


class SwiGLU(nnx.Module):
    """ViT-g's SwiGLUFFNFused: w12 produces [x1 | x2], output w3(silu(x1) * x2)."""

    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        init = _trunc_normal(0.02)
        self.w12 = nnx.Linear(cfg.embed_dim, 2 * cfg.ffn_hidden, kernel_init=init, rngs=rngs)
        self.w3 = nnx.Linear(cfg.ffn_hidden, cfg.embed_dim, kernel_init=init, rngs=rngs)

    def __call__(self, x):
        x1, x2 = jnp.split(self.w12(x), 2, axis=-1)
        return self.w3(jax.nn.silu(x1) * x2)


class Block(nnx.Module):
    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        d = cfg.embed_dim
        self.norm1 = LayerNorm(d, cfg.layer_norm_eps)
        self.attn = Attention(cfg, rngs=rngs)
        self.ls1 = LayerScale(d, cfg.layerscale_init)
        self.norm2 = LayerNorm(d, cfg.layer_norm_eps)
        self.mlp = SwiGLU(cfg, rngs=rngs) if cfg.ffn == "swiglu" else Mlp(cfg, rngs=rngs)
        self.ls2 = LayerScale(d, cfg.layerscale_init)

    def __call__(self, x):
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2(nnx.Module):
    """The DINOv2 ViT. ``DinoV2(config, rngs=nnx.Rngs(0))(images, stride=14)``.

    Most code uses the pure :func:`apply` on converted parameters instead of this stateful module.
    """

    def __init__(self, cfg: DinoV2Config, *, rngs: nnx.Rngs):
        self.config = cfg
        d = cfg.embed_dim
        init = _trunc_normal(0.02)
        self.patch_embed = PatchEmbed(cfg, rngs=rngs)
        self.cls_token = nnx.Param(init(rngs.params(), (1, 1, d)))
        self.pos_embed = nnx.Param(init(rngs.params(), (1, 1 + cfg.pos_grid**2, d)))
        if cfg.num_register_tokens:
            self.register_tokens = nnx.Param(init(rngs.params(), (1, cfg.num_register_tokens, d)))
        self.blocks = nnx.List([Block(cfg, rngs=rngs) for _ in range(cfg.depth)])
        self.norm = LayerNorm(d, cfg.layer_norm_eps)

    def _position_embeddings(self, grid: tuple[int, int], image_hw: tuple[int, int]):
        """(1 + gh*gw, D) float32 embeddings for the CLS token and the patch grid."""
        cfg = self.config
        pos = self.pos_embed.value[0].astype(jnp.float32)
        mats = grid_matrices(cfg.pos_grid, grid, image_hw, cfg.interpolation)
        if mats is None:
            return pos
        rows, cols = (jnp.asarray(m) for m in mats)
        patch = pos[1:].reshape(cfg.pos_grid, cfg.pos_grid, -1)
        hp = jax.lax.Precision.HIGHEST  # tiny, and must not drop to TF32/bf16 passes on accelerators
        patch = jnp.einsum("ai,ijd->ajd", rows, patch, precision=hp)
        patch = jnp.einsum("bj,ajd->abd", cols, patch, precision=hp)
        return jnp.concatenate([pos[:1], patch.reshape(grid[0] * grid[1], -1)], axis=0)

    def __call__(
        self,
        images: Float[Array, "B H W 3"],
        *,
        stride: int | None = None,
        intermediate: tuple[int, ...] = (),
    ) -> DinoV2Output:
        """Run the backbone on normalised images (ImageNet mean/std), any H, W >= patch_size.

        The activation dtype follows ``images`` (cast parameters with :func:`cast_params` for
        bf16); the final norm and the outputs are float32. ``intermediate`` names blocks by
        0-based index. Raises InputError for a bad shape, stride or block index.
        """
        cfg = self.config
        stride = cfg.patch_size if stride is None else int(stride)
        grid = check_input(cfg, images.shape, stride)
        blocks = _check_blocks(cfg, intermediate)
        b, h, w, _ = images.shape
        patches = self.patch_embed(images, stride).reshape(b, grid[0] * grid[1], -1)
        pos = self._position_embeddings(grid, (h, w)).astype(images.dtype)
        dtype = patches.dtype
        cls = jnp.broadcast_to(self.cls_token.value.astype(dtype) + pos[:1], (b, 1, cfg.embed_dim))
        parts = [cls]
        if cfg.num_register_tokens:
            regs = self.register_tokens.value.astype(dtype)
            parts.append(jnp.broadcast_to(regs, (b, cfg.num_register_tokens, cfg.embed_dim)))
        parts.append(patches + pos[1:])
        x = jnp.concatenate(parts, axis=1)
        kept = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in blocks:
                kept.append(x)
        x = self.norm(x, jnp.float32)
        r = 1 + cfg.num_register_tokens
        return DinoV2Output(
            cls=x[:, 0],
            patches=x[:, r:].reshape(b, grid[0], grid[1], cfg.embed_dim),
            registers=x[:, 1:r],
            intermediates=tuple(kept[blocks.index(i)] for i in intermediate),
        )


# XLA CPU options for a jit that runs the backbone (measured on ViT-S/14, benchmarks/backbone.py):
# - the YNNPACK fusion of the attention (dot, max, exp, dot in one library call) runs slower than
#   XLA's own batched matmuls and loops here, so it is switched off;
# - the NaN-propagating max that XLA emits by default costs 3x a plain max over the logits rows;
#   a NaN logit still makes its row NaN through ``logits - max``.
CPU_COMPILER_OPTIONS = {
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_enable_fast_min_max": True,
}


def compiler_options(backend: str | None = None) -> dict | None:
    """Options for ``jax.jit(..., compiler_options=...)`` of a function that runs the backbone.

    :data:`CPU_COMPILER_OPTIONS` when ``backend`` (default: JAX's default backend) is the CPU,
    else None. The featurizers and the engine pass them to their own jits; pass them to yours
    when you jit :func:`apply` yourself. They change speed, not the results: a NaN input still
    gives NaN descriptors (the plain max only drops NaN propagation through the max itself).
    """
    backend = jax.default_backend() if backend is None else backend
    return dict(CPU_COMPILER_OPTIONS) if backend == "cpu" else None


def check_input(cfg: DinoV2Config, shape: tuple, stride: int) -> tuple[int, int]:
    """Validate an image batch shape (B, H, W, 3) and stride; return the patch grid (gh, gw)."""
    if len(shape) != 4 or shape[-1] != 3:
        raise InputError(f"DINOv2 images must have shape (B, H, W, 3), got {tuple(shape)}")
    if not isinstance(stride, int) or stride < 1:
        raise InputError(f"patch stride must be a positive integer, got {stride!r}")
    p = cfg.patch_size
    h, w = shape[1], shape[2]
    if h < p or w < p:
        raise InputError(f"images of {h}x{w} pixels are smaller than the {p}-pixel patch")
    return 1 + (h - p) // stride, 1 + (w - p) // stride


def _check_blocks(cfg: DinoV2Config, intermediate) -> tuple[int, ...]:
    blocks = tuple(sorted(set(intermediate)))
    bad = [i for i in blocks if not isinstance(i, (int, np.integer)) or not 0 <= i < cfg.depth]
    if bad:
        raise InputError(f"intermediate block indices must lie in [0, {cfg.depth}), got {bad}")
    return blocks


@functools.lru_cache(maxsize=32)
def _abstract(config: DinoV2Config) -> tuple[nnx.GraphDef, nnx.State]:
    return nnx.split(nnx.eval_shape(lambda: DinoV2(config, rngs=nnx.Rngs(0))))


def graphdef(config: DinoV2Config) -> nnx.GraphDef:
    """The NNX graph definition of a config (cached; built abstractly, no weights allocated)."""
    return _abstract(config)[0]


def abstract_params(config: DinoV2Config) -> nnx.State:
    """A fresh parameter state of a config with ShapeDtypeStruct leaves (shape checks, loading)."""
    return jax.tree.map(lambda leaf: leaf, _abstract(config)[1])


def init_params(config: DinoV2Config, key: jax.Array) -> nnx.State:
    """Random parameters for speed tests and parity checks, deterministic in ``key``.

    Weights, tokens and position embeddings are normal(0, 0.02) clipped at 2 sigma, biases 0,
    LayerNorm scales 1, LayerScale ``config.layerscale_init``. Drawn on the host with NumPy: XLA
    would compile a random-number graph per tensor shape, which takes longer than the model.
    """
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    state = abstract_params(config)

    def draw(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        if name == "bias":
            return np.zeros(leaf.shape, np.float32)
        if name == "scale":
            return np.ones(leaf.shape, np.float32)
        if name == "gamma":
            return np.full(leaf.shape, config.layerscale_init, np.float32)
        return (0.02 * np.clip(rng.standard_normal(leaf.shape, np.float32), -2.0, 2.0)).astype(np.float32)

    pure = jax.tree_util.tree_map_with_path(draw, state.to_pure_dict())
    nnx.replace_by_pure_dict(state, jax.tree.map(jnp.asarray, pure))
    return state


def cast_params(params: nnx.State, dtype) -> nnx.State:
    """Floating-point parameters cast to ``dtype`` (e.g. ``jnp.bfloat16`` for the bf16 mode)."""
    return jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, params)


def apply(
    config: DinoV2Config,
    params: nnx.State,
    images: Float[Array, "B H W 3"],
    *,
    stride: int | None = None,
    intermediate: tuple[int, ...] = (),
    dtype=jnp.float32,
) -> DinoV2Output:
    """Pure forward pass: ``DinoV2Output`` of normalised images (B, H, W, 3).

    ``config``, ``stride``, ``intermediate`` and ``dtype`` are static; close over them or mark them
    static when jitting. ``dtype`` is the compute dtype: float32 (default) or bfloat16, in which
    case parameters and activations are cast while LayerNorm, softmax and outputs stay float32.
    Usable inside a caller's ``jax.jit`` (no host callbacks). Paper section 3.
    """
    if jnp.dtype(dtype) != jnp.float32:
        params = cast_params(params, dtype)
    model = nnx.merge(graphdef(config), params)
    return model(jnp.asarray(images).astype(dtype), stride=stride, intermediate=tuple(intermediate))
