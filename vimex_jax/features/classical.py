"""The weight-free classical featurizer: colour statistics and gradient histograms per patch.

What it is good for, honestly (README-ready):

    ``classical-v2`` describes each 14×14 patch by its colour (CIE Lab mean and spread, and a
    soft 4×4×4 RGB histogram), by the orientations of its intensity gradients (a SIFT-like
    2×2-cell × 8-orientation histogram, Gaussian weighted and L2-Hys normalised, after Lowe
    2004) and by the local thickness of the object's silhouette there (a granulometry: which
    of five square openings of the mask keep each pixel, after Matheron 1975). It needs no
    weights and runs anywhere JAX runs, on the same patch grid and API as DINOv2, so every
    command works on a fresh machine. It recognises a *particular object* seen
    again from a similar viewpoint (instance-level recognition) and separates parts that differ
    in colour or texture, such as the red handle on a white mug, or in thickness, such as a thin
    handle on a thick body whatever their colours. It knows nothing about
    categories: two different mugs are not more alike to it than a mug and a red ball of the
    same colours, and it is not robust to strong lighting changes or large viewpoint changes.
    For category-level tasks or semantic parts, convert a DINOv2 checkpoint
    (``vimex weights download dinov2_vitb14``) and use that.

Background. Section 4 crops are black outside the object mask. Pixels whose channels are all
below ``background_level`` are treated as background: they take no part in the colour
statistics or colour histograms, and a patch with no foreground pixel has a zero colour part.
A genuinely black object therefore describes itself by its gradients (its silhouette against
the black background included) only. Gradients are computed everywhere, so the object outline
is part of the description, as it is for DINOv2.

Layout of a descriptor (D = 8·cells² + 6 + bins³ + len(radii) + 1 = 108 by default), each
block scaled by its weight before the whole vector is L2-normalised:

    [ gradient histogram (cells, cells, orientations) | Lab mean (3), Lab std (3) |
      sqrt RGB histogram | sqrt thickness histogram ]

The global descriptor has the same layout over the whole crop: the mean of the patch gradient
histograms (re-normalised), and the colour statistics and the histograms of all foreground
pixels. ``thickness_radii=()`` drops the last block: that is ``classical-v1`` (D = 102), the
layout before the thickness block, kept for stores built with it.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from vimex_jax.errors import InputError
from vimex_jax.features.base import Descriptors, Featurizer, grid_size, l2_normalize

# sRGB (D65) → XYZ, IEC 61966-2-1; rows give X, Y, Z.
_RGB_TO_XYZ = np.array(
    [
        [0.412453, 0.357580, 0.180423],
        [0.212671, 0.715160, 0.072169],
        [0.019334, 0.119193, 0.950227],
    ],
    dtype=np.float32,
)
_D65_WHITE = np.array([0.950456, 1.0, 1.088754], dtype=np.float32)


@dataclasses.dataclass(frozen=True)
class ClassicalConfig:
    """Hyperparameters of :class:`ClassicalFeaturizer`; all are static (they fix shapes or code).

    patch_size, stride, image_size: the patch grid, as for DINOv2 (pixels).
    cells: spatial cells per patch side of the gradient histogram; orientations: its bins.
    hist_bins: soft bins per RGB channel of the colour histogram.
    clip: L2-Hys clipping level of the gradient block (Lowe 2004 uses 0.2).
    weight_gradient, weight_lab, weight_hist, weight_thickness: block weights before the final
    normalisation.
    background_level: pixels with every channel below it (in [0, 1]) are background.
    thickness_radii: half sizes (crop pixels) of the square openings of the thickness block
    (:func:`thickness_classes`); () leaves the block out (``classical-v1``).
    """

    patch_size: int = 14
    stride: int = 14
    image_size: int = 224
    cells: int = 2
    orientations: int = 8
    hist_bins: int = 4
    clip: float = 0.2
    weight_gradient: float = 1.0
    weight_lab: float = 1.0
    weight_hist: float = 0.8
    background_level: float = 4.0 / 255.0
    thickness_radii: tuple[int, ...] = (3, 6, 12, 24, 48)
    weight_thickness: float = 1.0

    @property
    def dim(self) -> int:
        thickness = len(self.thickness_radii) + 1 if self.thickness_radii else 0
        return self.cells * self.cells * self.orientations + 6 + self.hist_bins**3 + thickness

    def validate(self) -> None:
        for field in ("patch_size", "stride", "image_size", "cells", "orientations", "hist_bins"):
            value = getattr(self, field)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"classical featurizer: {field} must be a positive integer, got {value!r}")
        if self.stride > self.patch_size:
            raise InputError(
                f"classical featurizer: stride {self.stride} exceeds the patch size {self.patch_size}"
                " (pixels between patches would be ignored)"
            )
        grid_size(self.image_size, self.patch_size, self.stride)
        radii = tuple(self.thickness_radii)
        if any(not isinstance(r, (int, np.integer)) or r < 1 for r in radii) or list(radii) != sorted(set(radii)):
            raise InputError(
                f"classical featurizer: thickness_radii must be increasing positive integers, got {self.thickness_radii!r}"
            )
        if not 0.0 < self.clip <= 1.0:
            raise InputError(f"classical featurizer: clip must be in (0, 1], got {self.clip}")


def srgb_to_lab(rgb: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """sRGB in [0, 1] → CIE L*a*b* (D65): L in [0, 100], a and b roughly in [-128, 128].

    Matches ``cv2.cvtColor(float32 image, cv2.COLOR_RGB2Lab)`` to ~1e-3.
    """
    linear = jnp.where(
        rgb <= 0.04045, rgb / 12.92, ((jnp.maximum(rgb, 0.04045) + 0.055) / 1.055) ** 2.4
    )
    xyz = linear @ jnp.asarray(_RGB_TO_XYZ).T / jnp.asarray(_D65_WHITE)
    eps = (6.0 / 29.0) ** 3
    f = jnp.where(
        xyz > eps, jnp.cbrt(jnp.maximum(xyz, eps)), xyz / (3.0 * (6.0 / 29.0) ** 2) + 4.0 / 29.0
    )
    lightness = 116.0 * f[..., 1] - 16.0
    a = 500.0 * (f[..., 0] - f[..., 1])
    b = 200.0 * (f[..., 1] - f[..., 2])
    return jnp.stack([lightness, a, b], axis=-1)


def _soft_bins(x: Float[Array, "..."], bins: int) -> Float[Array, "... bins"]:
    """Linear (triangle) assignment of values in [0, 1] to ``bins`` centres; weights sum to 1."""
    t = jnp.clip(x * bins - 0.5, 0.0, bins - 1.0)
    centres = jnp.arange(bins, dtype=x.dtype)
    return jnp.maximum(0.0, 1.0 - jnp.abs(t[..., None] - centres))


def _orientation_bins(theta: Float[Array, "..."], bins: int) -> Float[Array, "... bins"]:
    """Circular linear assignment of angles (radians) to ``bins`` orientation bins."""
    t = (theta % (2.0 * math.pi)) * (bins / (2.0 * math.pi))
    d = jnp.abs(t[..., None] - jnp.arange(bins, dtype=theta.dtype))
    d = jnp.minimum(d, bins - d)
    return jnp.maximum(0.0, 1.0 - d)


def _cell_kernel(patch_size: int, cells: int) -> np.ndarray:
    """(P, P, cells*cells) pixel weights of each cell: Gaussian window × bilinear cell assignment.

    Lowe (2004): the Gaussian has σ of half the window width and each sample is shared between
    neighbouring cells by its distance to their centres, so a one-pixel shift changes the
    histogram smoothly instead of moving mass across a hard cell border.
    """
    u = np.arange(patch_size) + 0.5
    centre = patch_size / 2.0
    gauss = np.exp(-0.5 * ((u - centre) / (0.5 * patch_size)) ** 2)
    width = patch_size / cells
    cell_centres = (np.arange(cells) + 0.5) * width
    share = np.maximum(0.0, 1.0 - np.abs(u[:, None] - cell_centres[None, :]) / width)
    # Inside the outermost cell centres a sample belongs only to that cell.
    share = np.where(u[:, None] < cell_centres[0], (np.arange(cells) == 0)[None, :], share)
    share = np.where(u[:, None] > cell_centres[-1], (np.arange(cells) == cells - 1)[None, :], share)
    w1 = gauss[:, None] * share  # (P, cells)
    kernel = w1[:, None, :, None] * w1[None, :, None, :]  # (P, P, cy, cx)
    return kernel.reshape(patch_size, patch_size, cells * cells).astype(np.float32)


def _window_sum(x: Float[Array, "S S C"], size: int, stride: int) -> Float[Array, "h w C"]:
    """Sum over every ``size``×``size`` window at ``stride`` (the patch grid)."""
    return jax.lax.reduce_window(x, 0.0, jax.lax.add, (size, size, 1), (stride, stride, 1), "VALID")


def _gradients(lightness: Float[Array, "S S"]) -> tuple[Array, Array]:
    """Central differences with edge replication (so a border pixel sees no fake edge)."""
    p = jnp.pad(lightness, 1, mode="edge")
    gx = 0.5 * (p[1:-1, 2:] - p[1:-1, :-2])
    gy = 0.5 * (p[2:, 1:-1] - p[:-2, 1:-1])
    return gx, gy


def _l2_hys(v: Float[Array, "... D"], clip: float) -> Float[Array, "... D"]:
    return l2_normalize(jnp.minimum(l2_normalize(v), clip))


def _colour_stats(sums: Array, count: Array) -> Array:
    """[Lab mean, Lab std] scaled to order one, from sums of (Lab, Lab²) over ``count`` pixels."""
    denom = jnp.maximum(count, 1e-6)[..., None]
    mean = sums[..., :3] / denom
    var = jnp.maximum(sums[..., 3:] / denom - mean * mean, 0.0)
    std = jnp.sqrt(var + 1e-12)  # the offset keeps gradients finite at zero variance
    scale = jnp.asarray([100.0, 100.0, 100.0, 50.0, 50.0, 50.0])
    stats = jnp.concatenate([mean, std], axis=-1) / scale
    return jnp.where(count[..., None] > 0.5, stats, 0.0)


def _sqrt_hist(hist: Array, count: Array) -> Array:
    """Hellinger embedding: sqrt of the normalised histogram, so dot products are Bhattacharyya."""
    return jnp.sqrt(hist / jnp.maximum(count, 1e-6)[..., None]) * (count[..., None] > 0.5)


def _box_counts(x: Float[Array, "S S"], radii: tuple[int, ...]) -> list[Array]:
    """Sums of ``x`` over the (2r+1)² box around each pixel for every r in ``radii``, outside
    the crop counting 0: four lookups per radius in one summed-area table."""
    size = x.shape[0]
    pad = max(radii)
    sat = jnp.cumsum(jnp.cumsum(jnp.pad(x, ((pad + 1, pad), (pad + 1, pad))), axis=0), axis=1)
    out = []
    for r in radii:
        hi, lo = slice(pad + 1 + r, pad + 1 + r + size), slice(pad - r, pad - r + size)
        out.append(sat[hi, hi] - sat[lo, hi] - sat[hi, lo] + sat[lo, lo])
    return out


def thickness_classes(fg: Float[Array, "S S"], radii: tuple[int, ...]) -> Float[Array, "S S K"]:
    """One-hot local thickness of every foreground pixel: class k when the pixel survives the
    morphological opening by the square of radius ``radii[k-1]`` but not by ``radii[k]``.

    The opening (erosion then dilation) keeps the pixels covered by some (2r+1)² square that fits
    inside the silhouette, so the class is the size of the largest such square: a granulometry
    (Matheron 1975). It is colour-free: a handle is thin and a body thick whatever they are
    painted. K = len(radii) + 1; background pixels are all zero. Erosion: the box around a
    pixel holds only foreground; dilation: the box around it touches an eroded pixel. Both are
    box counts from summed-area tables (integers below 2^24, exact in float32), so the cost
    does not grow with the radius.
    """
    survived = [fg]
    for r, count in zip(radii, _box_counts(fg, radii)):
        k = 2 * r + 1
        eroded = (count > k * k - 0.5).astype(fg.dtype)
        survived.append((_box_counts(eroded, (r,))[0] > 0.5).astype(fg.dtype) * fg)
    survived.append(jnp.zeros_like(fg))
    levels = jnp.stack(survived, axis=-1)
    return levels[..., :-1] - levels[..., 1:]


def describe_one(cfg: ClassicalConfig, crop: Float[Array, "S S 3"]) -> tuple[Array, Array]:
    """Descriptors of one crop in [0, 1] RGB: global (D,) and spatial (h, w, D), unit norm."""
    p, s = cfg.patch_size, cfg.stride
    lab = srgb_to_lab(crop)
    fg = (jnp.max(crop, axis=-1) >= cfg.background_level).astype(crop.dtype)

    # Gradient-orientation histograms: per-pixel magnitude spread over orientation bins, then
    # each cell's Gaussian/bilinear window summed over every patch by one strided convolution.
    gx, gy = _gradients(lab[..., 0] / 100.0)
    mag = jnp.sqrt(gx * gx + gy * gy)
    orient = mag[..., None] * _orientation_bins(jnp.arctan2(gy, gx), cfg.orientations)  # (S, S, O)
    kernel = jnp.asarray(_cell_kernel(p, cfg.cells))[:, :, None, :]  # (P, P, 1, cells²)
    hog = jax.lax.conv_general_dilated(
        jnp.moveaxis(orient, -1, 0)[..., None],  # orientations as batch: (O, S, S, 1)
        kernel,
        window_strides=(s, s),
        padding="VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        precision=jax.lax.Precision.HIGHEST,
    )  # (O, h, w, cells²)
    hog = jnp.moveaxis(hog, 0, -1)  # (h, w, cells², O)
    hog = _l2_hys(hog.reshape(hog.shape[:2] + (-1,)), cfg.clip)

    # Colour: sums of (Lab, Lab², histogram, count) over foreground pixels of each patch.
    rgb_bins = _soft_bins(crop, cfg.hist_bins)  # (S, S, 3, bins)
    hist = jnp.einsum("...i,...j,...k->...ijk", rgb_bins[..., 0, :], rgb_bins[..., 1, :], rgb_bins[..., 2, :])
    hist = hist.reshape(hist.shape[:2] + (-1,))
    blocks = [lab, lab * lab, hist]
    if cfg.thickness_radii:
        blocks.append(thickness_classes(fg, cfg.thickness_radii))
    per_pixel = fg[..., None] * jnp.concatenate(blocks + [jnp.ones_like(fg)[..., None]], axis=-1)
    sums = _window_sum(per_pixel, p, s)
    whole = jnp.sum(per_pixel, axis=(0, 1))

    def assemble(grad, colour_sums):
        count = colour_sums[..., -1]
        n_hist = cfg.hist_bins**3
        parts = [
            cfg.weight_gradient * grad,
            cfg.weight_lab * _colour_stats(colour_sums[..., :6], count),
            cfg.weight_hist * _sqrt_hist(colour_sums[..., 6 : 6 + n_hist], count),
        ]
        if cfg.thickness_radii:
            parts.append(cfg.weight_thickness * _sqrt_hist(colour_sums[..., 6 + n_hist : -1], count))
        return l2_normalize(jnp.concatenate(parts, axis=-1))

    spatial = assemble(hog, sums)
    glb = assemble(l2_normalize(jnp.mean(hog, axis=(0, 1))), whole)
    return glb, spatial


class ClassicalFeaturizer(Featurizer):
    """Weight-free featurizer ``classical-v2`` on the DINOv2 patch grid (see the module docstring).

    ``ClassicalFeaturizer(stride=7)`` or ``ClassicalFeaturizer(config=ClassicalConfig(...))``.
    Calling it on crops (B, S, S, 3) in [0, 1] returns :class:`Descriptors` with global (B, D)
    and spatial (B, h, w, D), h = w = 1 + (S − 14) // stride, D = :attr:`dim` (108 by default;
    102 for ``classical-v1``, ``thickness_radii=()``). Bad sizes raise
    :class:`~vimex_jax.errors.InputError`.
    """

    name = "classical-v2"

    def __init__(self, config: ClassicalConfig | None = None, *, dtype: str = "float32", **overrides):
        config = dataclasses.replace(config or ClassicalConfig(), **overrides)
        config.validate()
        if jnp.dtype(dtype) not in (jnp.dtype("float32"), jnp.dtype("bfloat16"), jnp.dtype("float16")):
            raise InputError(f"classical featurizer: dtype must be float32, bfloat16 or float16, got {dtype}")
        self.config = config
        self.name = "classical-v2" if config.thickness_radii else "classical-v1"
        self.dtype = jnp.dtype(dtype)
        self.dim = config.dim
        self.patch_size = config.patch_size
        self.stride = config.stride
        self.image_size = config.image_size
        self.params = None

    def identity(self) -> dict:
        ident = super().identity()
        # Lists, not tuples, so an identity read back from JSON compares equal.
        ident["config"] = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self.config).items()}
        return ident

    def apply(self, params, crops: Float[Array, "B S S 3"]) -> Descriptors:
        """Pure descriptors of crops in [0, 1]; ``params`` is unused (``None``)."""
        del params
        # Statistics in float32 whatever the output dtype: squared Lab sums overflow half floats.
        glb, spatial = jax.vmap(lambda c: describe_one(self.config, c))(crops.astype(jnp.float32))
        return Descriptors(glb.astype(self.dtype), spatial.astype(self.dtype))
