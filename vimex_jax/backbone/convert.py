"""PyTorch DINOv2 checkpoints → parameters of :class:`vimex_jax.backbone.dinov2.DinoV2`.

Two key layouts are understood:

* torch hub (facebookresearch/dinov2): ``patch_embed.proj.weight``, ``blocks.N.attn.qkv.weight``,
  ``blocks.N.ls1.gamma``, ``blocks.N.mlp.fc1`` / ``mlp.w12`` + ``mlp.w3`` (ViT-g), ``norm.weight``,
  ``cls_token``, ``pos_embed``, ``register_tokens``; also the chunked ``blocks.C.N.`` layout of
  training checkpoints (``block_chunks > 0``).
* transformers ``Dinov2Model`` / ``Dinov2WithRegistersModel``, both the file layout
  (``attention.attention.query``, ``attention.output.dense``, ``mlp.weights_in``/``weights_out``)
  and transformers 5's in-memory layout (``attention.q_proj``, ``mlp.gate_proj``/``up_proj``/
  ``down_proj``), with or without a ``dinov2.`` / ``model.`` prefix.

The conversion is a table with strict checks: every parameter filled, every source key used, every
shape equal. Anything else is one :class:`FileFormatError` listing all unknown, missing and
mis-shaped keys. Keys ignored on purpose, because inference never uses them: ``mask_token``
(masked-image pretraining), and the classification head / pooler of transformers'
``Dinov2ForImageClassification`` (``classifier.*``, ``pooler.*``).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from vimex_jax.backbone import dinov2
from vimex_jax.backbone.dinov2 import DinoV2Config
from vimex_jax.backbone.interpolate import Interpolation
from vimex_jax.errors import FileFormatError, InputError, MismatchError

HUB, HF = "torch_hub", "transformers"
_IGNORED = re.compile(r"^(mask_token|embeddings\.mask_token|classifier\..*|pooler\..*)$")
_PREFIXES = ("module.", "teacher.backbone.", "student.backbone.", "backbone.", "dinov2.", "model.")


# -- reading files ------------------------------------------------------------------------------
def load_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a checkpoint into ``{key: float array}``.

    ``.safetensors`` is read with ``safetensors.numpy``; ``.pth`` / ``.pt`` / ``.bin`` with
    ``torch.load(weights_only=True)`` (torch is imported only here; bfloat16 tensors become
    float32). A training checkpoint wrapping the weights in ``model`` / ``state_dict`` / ``teacher``
    is unwrapped. Raises FileFormatError naming the file when it is missing, truncated, corrupt
    or not a state dict, and when torch is needed but not installed.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileFormatError(f"checkpoint {path!r} does not exist or is not a file")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".safetensors":
        try:
            from safetensors.numpy import load_file

            raw = load_file(path)
        except Exception as e:  # safetensors raises its own error types for damaged headers
            raise FileFormatError(f"cannot read safetensors checkpoint {path!r}: {e}") from None
    elif ext in (".pth", ".pt", ".bin"):
        raw = _torch_load(path)
    else:
        raise FileFormatError(
            f"checkpoint {path!r}: unknown extension {ext!r} (expected .safetensors, .pth, .pt or .bin)"
        )
    return _unwrap(raw, path)


def _torch_load(path: str):
    try:
        import torch
    except ImportError:
        raise FileFormatError(
            f"reading the PyTorch checkpoint {path!r} needs torch, which is not installed: "
            "`pip install torch` (CPU build is enough), or convert it to .safetensors elsewhere"
        ) from None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError/EOFError/UnpicklingError for damaged files
        raise FileFormatError(f"cannot read PyTorch checkpoint {path!r} (truncated or corrupt?): {e}") from None

    def to_numpy(v):
        if isinstance(v, torch.Tensor):
            v = v.detach().cpu()
            if v.dtype == torch.bfloat16:
                v = v.float()
            return v.numpy()
        if isinstance(v, Mapping):
            return {k: to_numpy(x) for k, x in v.items()}
        return v

    return to_numpy(obj)


def _unwrap(raw, path: str) -> dict[str, np.ndarray]:
    for wrapper in ("teacher", "model", "state_dict"):
        if isinstance(raw, Mapping) and isinstance(raw.get(wrapper), Mapping):
            raw = raw[wrapper]
            break
    if not isinstance(raw, Mapping) or not raw:
        raise FileFormatError(f"checkpoint {path!r} does not hold a non-empty state dict")
    bad = sorted(k for k, v in raw.items() if not isinstance(v, np.ndarray))
    if bad:
        raise FileFormatError(f"checkpoint {path!r}: entries that are not tensors: {bad[:10]}")
    return {str(k): v for k, v in raw.items()}


# -- what the file is -----------------------------------------------------------------------------
def _strip_prefix(sd: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    sd = dict(sd)
    stripped = True
    while stripped:  # wrappers nest, e.g. "module.backbone."
        stripped = False
        for prefix in _PREFIXES:
            if any(k.startswith(prefix) for k in sd):
                # Keys outside the prefix (a classifier head beside "dinov2.") stay for the
                # strictness check; only the backbone part moves.
                sd = {(k[len(prefix) :] if k.startswith(prefix) else k): v for k, v in sd.items()}
                stripped = True
                break
    return sd


def _source(sd: Mapping[str, np.ndarray]) -> str:
    if "pos_embed" in sd or any(k.startswith("blocks.") for k in sd):
        return HUB
    if "embeddings.position_embeddings" in sd or any(k.startswith("encoder.layer.") for k in sd):
        return HF
    raise FileFormatError(
        "not a DINOv2 state dict (neither torch-hub `pos_embed`/`blocks.*` nor transformers "
        f"`embeddings.*`/`encoder.layer.*` keys); first keys: {sorted(sd)[:8]}"
    )


def _unchunk(sd: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    # Training checkpoints with block_chunks > 0 name blocks "blocks.<chunk>.<index>."; the index is global.
    pat = re.compile(r"^blocks\.\d+\.(\d+)\.(.*)$")
    if not any(pat.match(k) for k in sd):
        return sd
    return {(f"blocks.{m.group(1)}.{m.group(2)}" if (m := pat.match(k)) else k): v for k, v in sd.items()}


def _shape(sd, key):
    return tuple(sd[key].shape) if key in sd else None


def _infer_config(sd: Mapping[str, np.ndarray], source: str) -> DinoV2Config:
    """Architecture from tensor shapes; official sizes get their torch-hub variant name."""
    if source == HUB:
        pos, prefix, reg_key = "pos_embed", "blocks.", "register_tokens"
        swiglu = any(".mlp.w12." in k for k in sd)
        hidden_key = "blocks.0.mlp.w12.weight" if swiglu else "blocks.0.mlp.fc1.weight"
    else:
        pos, prefix, reg_key = "embeddings.position_embeddings", "encoder.layer.", "embeddings.register_tokens"
        swiglu = any(".mlp.weights_in." in k or ".mlp.gate_proj." in k for k in sd)
        hidden_key = None
    if pos not in sd or sd[pos].ndim != 3:
        raise FileFormatError(f"state dict has no usable position embedding {pos!r} (shape {_shape(sd, pos)})")
    n_pos, embed_dim = sd[pos].shape[1] - 1, sd[pos].shape[2]
    grid = int(round(np.sqrt(n_pos)))
    if grid * grid != n_pos:
        raise FileFormatError(f"{pos!r} holds {n_pos} patch positions, not a square grid")
    depth = 1 + max((int(m.group(1)) for k in sd if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))), default=-1)
    if depth == 0:
        raise FileFormatError(f"state dict has no transformer blocks ({prefix}N.*)")
    registers = sd[reg_key].shape[1] if reg_key in sd and sd[reg_key].ndim == 3 else 0
    ffn = "swiglu" if swiglu else "mlp"
    mlp_ratio = 4.0
    if hidden_key and hidden_key in sd and ffn == "mlp":
        mlp_ratio = sd[hidden_key].shape[0] / embed_dim
    if source == HF and ffn == "mlp" and f"{prefix}0.mlp.fc1.weight" in sd:
        mlp_ratio = sd[f"{prefix}0.mlp.fc1.weight"].shape[0] / embed_dim
    variant = _official_name(embed_dim, depth, ffn, registers)
    if variant is not None:
        official = dinov2.config_for(variant)
        num_heads = official.num_heads
    else:
        # Head count is not stored; every official DINOv2 uses 64-wide heads.
        variant, num_heads = f"dinov2_custom_d{embed_dim}_l{depth}", max(1, embed_dim // 64)
    policy = _policy(source, registers)
    return DinoV2Config(
        variant=variant,
        embed_dim=embed_dim,
        depth=depth,
        num_heads=num_heads,
        num_register_tokens=registers,
        ffn=ffn,
        mlp_ratio=mlp_ratio,
        pos_grid=grid,
        interpolation=policy,
    )


def _official_name(embed_dim: int, depth: int, ffn: str, registers: int) -> str | None:
    for name in dinov2.VARIANTS:
        c = dinov2.config_for(name)
        if (c.embed_dim, c.depth, c.ffn, c.num_register_tokens) == (embed_dim, depth, ffn, registers):
            return name
    return None


def _policy(source: str, registers: int) -> Interpolation:
    """The position-embedding interpolation of the PyTorch model class a checkpoint belongs to."""
    if source == HUB:
        return Interpolation.SIZE_ANTIALIAS if registers else Interpolation.SCALE_OFFSET
    return Interpolation.SIZE_ANTIALIAS if registers else Interpolation.SIZE


# -- the table ------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Row:
    target: tuple  # path into the parameter state
    sources: tuple[tuple[str, tuple[int, ...]], ...]  # (key, expected shape)
    combine: Callable[..., np.ndarray]


def _linear(target, key, n_in, n_out):
    """torch Linear (out, in) weight and (out,) bias → Flax kernel (in, out) and bias."""
    return [
        _Row((*target, "kernel"), ((f"{key}.weight", (n_out, n_in)),), lambda w: w.T),
        _Row((*target, "bias"), ((f"{key}.bias", (n_out,)),), lambda b: b),
    ]


def _fused_linear(target, keys, n_in, n_out_each):
    """Several torch Linears stacked along the output axis (q|k|v, or gate|up) → one kernel."""
    return [
        _Row((*target, "kernel"), tuple((f"{k}.weight", (n_out_each, n_in)) for k in keys),
             lambda *ws: np.concatenate(ws, axis=0).T),
        _Row((*target, "bias"), tuple((f"{k}.bias", (n_out_each,)) for k in keys),
             lambda *bs: np.concatenate(bs, axis=0)),
    ]


def _norm(target, key, d):
    return [
        _Row((*target, "scale"), ((f"{key}.weight", (d,)),), lambda w: w),
        _Row((*target, "bias"), ((f"{key}.bias", (d,)),), lambda b: b),
    ]


def _table(cfg: DinoV2Config, source: str, hf_v5: bool) -> list[_Row]:
    d, p, h = cfg.embed_dim, cfg.patch_size, cfg.ffn_hidden
    n_pos = 1 + cfg.pos_grid**2
    oihw_to_hwio = lambda w: w.transpose(2, 3, 1, 0)  # noqa: E731
    rows: list[_Row] = []
    if source == HUB:
        rows += [
            _Row(("patch_embed", "proj", "kernel"), (("patch_embed.proj.weight", (d, 3, p, p)),), oihw_to_hwio),
            _Row(("patch_embed", "proj", "bias"), (("patch_embed.proj.bias", (d,)),), lambda b: b),
            _Row(("cls_token",), (("cls_token", (1, 1, d)),), lambda x: x),
            _Row(("pos_embed",), (("pos_embed", (1, n_pos, d)),), lambda x: x),
        ]
        if cfg.num_register_tokens:
            rows.append(_Row(("register_tokens",), (("register_tokens", (1, cfg.num_register_tokens, d)),), lambda x: x))
        rows += _norm(("norm",), "norm", d)
        for i in range(cfg.depth):
            b, t = f"blocks.{i}", ("blocks", i)
            rows += _norm((*t, "norm1"), f"{b}.norm1", d)
            rows += _linear((*t, "attn", "qkv"), f"{b}.attn.qkv", d, 3 * d)
            rows += _linear((*t, "attn", "proj"), f"{b}.attn.proj", d, d)
            rows.append(_Row((*t, "ls1", "gamma"), ((f"{b}.ls1.gamma", (d,)),), lambda g: g))
            rows += _norm((*t, "norm2"), f"{b}.norm2", d)
            if cfg.ffn == "swiglu":
                rows += _linear((*t, "mlp", "w12"), f"{b}.mlp.w12", d, 2 * h)
                rows += _linear((*t, "mlp", "w3"), f"{b}.mlp.w3", h, d)
            else:
                rows += _linear((*t, "mlp", "fc1"), f"{b}.mlp.fc1", d, h)
                rows += _linear((*t, "mlp", "fc2"), f"{b}.mlp.fc2", h, d)
            rows.append(_Row((*t, "ls2", "gamma"), ((f"{b}.ls2.gamma", (d,)),), lambda g: g))
        return rows
    e = "embeddings"
    rows += [
        _Row(("patch_embed", "proj", "kernel"), ((f"{e}.patch_embeddings.projection.weight", (d, 3, p, p)),), oihw_to_hwio),
        _Row(("patch_embed", "proj", "bias"), ((f"{e}.patch_embeddings.projection.bias", (d,)),), lambda b: b),
        _Row(("cls_token",), ((f"{e}.cls_token", (1, 1, d)),), lambda x: x),
        _Row(("pos_embed",), ((f"{e}.position_embeddings", (1, n_pos, d)),), lambda x: x),
    ]
    if cfg.num_register_tokens:
        rows.append(_Row(("register_tokens",), ((f"{e}.register_tokens", (1, cfg.num_register_tokens, d)),), lambda x: x))
    rows += _norm(("norm",), "layernorm", d)
    for i in range(cfg.depth):
        b, t = f"encoder.layer.{i}", ("blocks", i)
        rows += _norm((*t, "norm1"), f"{b}.norm1", d)
        if hf_v5:
            qkv, out = [f"{b}.attention.{n}_proj" for n in "qkv"], f"{b}.attention.o_proj"
        else:
            qkv, out = [f"{b}.attention.attention.{n}" for n in ("query", "key", "value")], f"{b}.attention.output.dense"
        rows += _fused_linear((*t, "attn", "qkv"), qkv, d, d)
        rows += _linear((*t, "attn", "proj"), out, d, d)
        rows.append(_Row((*t, "ls1", "gamma"), ((f"{b}.layer_scale1.lambda1", (d,)),), lambda g: g))
        rows += _norm((*t, "norm2"), f"{b}.norm2", d)
        if cfg.ffn == "swiglu":
            if hf_v5:
                # gate_proj / up_proj are the two halves [x1 | x2] of the hub's w12.
                rows += _fused_linear((*t, "mlp", "w12"), [f"{b}.mlp.gate_proj", f"{b}.mlp.up_proj"], d, h)
                rows += _linear((*t, "mlp", "w3"), f"{b}.mlp.down_proj", h, d)
            else:
                rows += _linear((*t, "mlp", "w12"), f"{b}.mlp.weights_in", d, 2 * h)
                rows += _linear((*t, "mlp", "w3"), f"{b}.mlp.weights_out", h, d)
        else:
            rows += _linear((*t, "mlp", "fc1"), f"{b}.mlp.fc1", d, h)
            rows += _linear((*t, "mlp", "fc2"), f"{b}.mlp.fc2", h, d)
        rows.append(_Row((*t, "ls2", "gamma"), ((f"{b}.layer_scale2.lambda1", (d,)),), lambda g: g))
    return rows


def _set(tree: dict, path: tuple, value):
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def convert_state_dict(
    sd: Mapping[str, np.ndarray],
    variant: str | DinoV2Config | None = None,
    *,
    interpolation: Interpolation | str | None = None,
) -> tuple[DinoV2Config, nnx.State]:
    """A PyTorch DINOv2 state dict → ``(config, params)`` for :func:`dinov2.apply`.

    sd:            ``{key: array}`` as from :func:`load_state_dict` (torch-hub or transformers keys).
    variant:       torch-hub variant name (``"dinov2_vitb14_reg"``), a full :class:`DinoV2Config`
                   (custom sizes, e.g. tests), or None to infer it from the tensor shapes. The
                   position-embedding policy always follows the file unless overridden.
    interpolation: override of the position-embedding policy; by default it follows the file's
                   source (hub plain: scale factor +0.1; hub ``_reg`` and transformers with
                   registers: size + antialias; transformers plain: size).
    Returns the config and an ``nnx.State`` of float32 arrays. Raises FileFormatError listing every
    unknown, missing and mis-shaped key; MismatchError when the file is not the named variant.
    """
    if not isinstance(sd, Mapping) or not sd:
        raise InputError("convert_state_dict needs a non-empty mapping of key -> array")
    sd = _unchunk(_strip_prefix({k: np.asarray(v) for k, v in sd.items()}))
    source = _source(sd)
    inferred = _infer_config(sd, source)
    if variant is None:
        cfg = inferred
    else:
        if isinstance(variant, DinoV2Config):
            cfg = dataclasses.replace(variant, interpolation=inferred.interpolation)
        else:
            cfg = dataclasses.replace(
                dinov2.config_for(variant), interpolation=inferred.interpolation, pos_grid=inferred.pos_grid
            )
        arch = lambda c: (c.embed_dim, c.depth, c.ffn, c.num_register_tokens)  # noqa: E731
        if arch(cfg) != arch(inferred):
            raise MismatchError(
                f"state dict is {inferred.variant} (dim {inferred.embed_dim}, depth {inferred.depth}, "
                f"ffn {inferred.ffn}, {inferred.num_register_tokens} registers), not {cfg.variant} "
                f"(dim {cfg.embed_dim}, depth {cfg.depth}, ffn {cfg.ffn}, {cfg.num_register_tokens} registers)"
            )
    if interpolation is not None:
        cfg = dataclasses.replace(cfg, interpolation=Interpolation(interpolation))

    hf_v5 = any(".attention.q_proj." in k for k in sd)
    rows = _table(cfg, source, hf_v5)
    used: set[str] = set()
    missing, wrong = [], []
    pure: dict = {}
    for row in rows:
        ok = True
        for key, shape in row.sources:
            used.add(key)
            if key not in sd:
                missing.append(key)
                ok = False
            elif tuple(sd[key].shape) != shape:
                wrong.append(f"{key}: {tuple(sd[key].shape)} (expected {shape})")
                ok = False
        if ok:
            value = row.combine(*(sd[k] for k, _ in row.sources))
            _set(pure, row.target, np.ascontiguousarray(value, dtype=np.float32))
    unknown = sorted(k for k in sd if k not in used and not _IGNORED.match(k))
    if missing or wrong or unknown:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)}: {', '.join(missing)}")
        if wrong:
            parts.append(f"wrong shape {len(wrong)}: {', '.join(wrong)}")
        if unknown:
            parts.append(f"unknown {len(unknown)}: {', '.join(unknown)}")
        raise FileFormatError(f"{source} state dict does not match {cfg.variant}: " + "; ".join(parts))

    state = dinov2.abstract_params(cfg)
    nnx.replace_by_pure_dict(state, jax.tree.map(jnp.asarray, pure))
    return cfg, state


def load(
    path: str | os.PathLike,
    variant: str | DinoV2Config | None = None,
    *,
    interpolation: Interpolation | str | None = None,
) -> tuple[DinoV2Config, nnx.State]:
    """:func:`load_state_dict` then :func:`convert_state_dict`; errors name the file."""
    sd = load_state_dict(path)
    try:
        return convert_state_dict(sd, variant, interpolation=interpolation)
    except (FileFormatError, MismatchError) as e:
        raise type(e)(f"{os.fspath(path)}: {e}") from None
