"""Position-embedding interpolation matrices that reproduce PyTorch's ``F.interpolate`` bicubic.

DINOv2 checkpoints store position embeddings for an ``M x M`` patch grid (M = 37 for the official
518-pixel models). Other input sizes or patch strides (paper section 3) need them resampled to the
actual ``gh x gw`` grid, and each PyTorch source does it slightly differently (see
:class:`Interpolation`). ``jax.image.resize`` uses another cubic kernel and another antialiasing
rule, so it does not match; instead we build the separable resampling operator on the host in
NumPy -- one ``(g_out, M)`` matrix per axis -- and apply it inside the jitted model as two einsums.
The matrices are compile-time constants, so the model stays free of host callbacks.
"""

from __future__ import annotations

import enum
import functools
import math

import numpy as np

from vimex_jax.errors import InputError


class Interpolation(str, enum.Enum):
    """How the PyTorch model a checkpoint came from resizes its position embeddings.

    SCALE_OFFSET:   torch-hub plain models (``dinov2_vits14`` ...): bicubic with
                    ``scale_factor = (g + 0.1) / M``, no antialias.
    SIZE:           transformers ``Dinov2Model``: bicubic with ``size = g``, no antialias.
    SIZE_ANTIALIAS: torch-hub ``_reg`` models and transformers ``Dinov2WithRegistersModel``:
                    bicubic with ``size = g`` and ``antialias=True``.
    """

    SCALE_OFFSET = "scale_offset"
    SIZE = "size"
    SIZE_ANTIALIAS = "size_antialias"


# The historical DINO kludge (facebookresearch/dino issue 8), kept by the hub plain models.
INTERPOLATE_OFFSET = 0.1
_CUBIC_A = -0.75  # PyTorch's bicubic without antialias
_AA_CUBIC_A = -0.5  # PyTorch's antialiased bicubic (Pillow's)


def _cubic(x: np.ndarray, a: float) -> np.ndarray:
    """Keys cubic convolution kernel with parameter ``a``, evaluated at ``x``."""
    x = np.abs(x)
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    far = ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


def _source_scale(in_size: int, out_size: int, scale_factor: float | None) -> np.float32:
    # PyTorch's area_pixel_compute_scale (align_corners=False): a given scale factor wins over
    # the size ratio, which is why the +0.1 offset changes values, not only the output size.
    if scale_factor is not None and scale_factor > 0:
        return np.float32(1.0 / scale_factor)
    return np.float32(in_size / out_size)


def _bicubic_matrix(in_size: int, out_size: int, scale_factor: float | None) -> np.ndarray:
    """PyTorch ``upsample_bicubic2d`` along one axis (CPU kernel, align_corners=False)."""
    scale = _source_scale(in_size, out_size, scale_factor)
    dst = np.arange(out_size, dtype=np.float64)
    # PyTorch's float opmath evaluates scale * (i + 0.5) - 0.5 with one rounding (fused
    # multiply-add), which we mimic in float64 and round once; a two-rounding float32 version is
    # off by an ulp of the index (~3e-6 in the weights at g = 64). Cubic mode does not clamp the
    # source index at 0, but guard_index_and_lambda clamps the base index and the fraction.
    real = (np.float64(scale) * (dst + 0.5) - 0.5).astype(np.float32)
    base = np.minimum(np.floor(real).astype(np.int64), in_size - 1)
    t = np.clip(real - base.astype(np.float32), 0.0, 1.0).astype(np.float64)
    weights = np.stack(
        [_cubic(t + 1.0, _CUBIC_A), _cubic(t, _CUBIC_A), _cubic(1.0 - t, _CUBIC_A), _cubic(2.0 - t, _CUBIC_A)],
        axis=1,
    )
    mat = np.zeros((out_size, in_size), dtype=np.float64)
    for k in range(4):
        # Out-of-range taps read the border sample (upsample_get_value_bounded).
        idx = np.clip(base + k - 1, 0, in_size - 1)
        np.add.at(mat, (np.arange(out_size), idx), weights[:, k])
    return mat


def _bicubic_aa_matrix(in_size: int, out_size: int, scale_factor: float | None) -> np.ndarray:
    """PyTorch ``_upsample_bicubic2d_aa`` along one axis (Pillow-style, renormalised at borders)."""
    f32 = np.float32
    # float32 throughout, as PyTorch computes these weights for float inputs (float64 here is
    # ~3e-6 off when upsampling 37 -> 100).
    scale = _source_scale(in_size, out_size, scale_factor)
    support = f32(2.0) * scale if scale >= 1.0 else f32(2.0)
    invscale = f32(1.0) / scale if scale >= 1.0 else f32(1.0)
    mat = np.zeros((out_size, in_size), dtype=np.float32)
    for i in range(out_size):
        center = scale * (f32(i) + f32(0.5))
        # C++ int64 casts truncate toward zero.
        xmin = max(int(center - support + f32(0.5)), 0)
        xmax = min(int(center + support + f32(0.5)), in_size)
        j = np.arange(xmin, xmax).astype(f32)
        w = _cubic((j - center + f32(0.5)) * invscale, _AA_CUBIC_A).astype(f32)
        total = f32(0.0)
        for v in w:
            total = f32(total + v)
        mat[i, xmin:xmax] = w / total if total != 0.0 else w
    return mat


@functools.lru_cache(maxsize=256)
def axis_matrix(in_size: int, out_size: int, policy: Interpolation) -> np.ndarray:
    """The ``(out_size, in_size)`` float32 matrix resampling one axis of an embedding grid.

    Reproduces ``F.interpolate(..., mode="bicubic", align_corners=False)`` of the PyTorch model
    named by ``policy`` for an output of ``out_size`` patches. Cached per (sizes, policy); the
    returned array is read-only. Raises InputError for non-positive sizes.
    """
    if in_size < 1 or out_size < 1:
        raise InputError(f"interpolation sizes must be positive, got in={in_size} out={out_size}")
    policy = Interpolation(policy)
    if policy is Interpolation.SCALE_OFFSET:
        factor = (out_size + INTERPOLATE_OFFSET) / in_size
        produced = math.floor(in_size * factor)
        if produced != out_size:
            raise InputError(f"scale factor {factor} maps {in_size} to {produced}, not {out_size} patches")
        mat = _bicubic_matrix(in_size, out_size, factor)
    elif policy is Interpolation.SIZE:
        mat = _bicubic_matrix(in_size, out_size, None)
    else:
        mat = _bicubic_aa_matrix(in_size, out_size, None)
    mat = mat.astype(np.float32)
    mat.setflags(write=False)
    return mat


def skips_interpolation(pos_grid: int, grid: tuple[int, int], image_hw: tuple[int, int]) -> bool:
    """Whether the PyTorch models use the stored embeddings unchanged.

    Both torch-hub and transformers skip when the token count equals the stored one and the input
    image is square (``npatch == N and w == h``); otherwise they interpolate, even to the same grid.
    """
    return grid[0] * grid[1] == pos_grid * pos_grid and image_hw[0] == image_hw[1]


@functools.lru_cache(maxsize=256)
def grid_matrices(
    pos_grid: int, grid: tuple[int, int], image_hw: tuple[int, int], policy: Interpolation
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(rows (gh, M), cols (gw, M))`` resampling matrices, or ``None`` when PyTorch skips."""
    if skips_interpolation(pos_grid, grid, image_hw):
        return None
    return axis_matrix(pos_grid, grid[0], policy), axis_matrix(pos_grid, grid[1], policy)
