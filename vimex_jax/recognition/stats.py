"""Negative-set statistics from running sums, exact in one streaming pass (docs/design.md, "Negative-set statistics").

With ``m_a`` the (weighted) mean spatial descriptor of negative image a, a store keeps
``M``, ``Σ_a m_a`` and ``Σ_a |m_a|²``. From them, with no sampling:

- ``c_mean`` = mean of ``z·z'`` over descriptor pairs from two different images
  = ``(|Σ m_a|² − Σ |m_a|²) / (M (M − 1))`` (the null-class logit of the part fields);
- ``c_A`` = mean over ``z ∈ A`` of ``z · m̄``, ``m̄ = Σ m_a / M`` (the occluded-voxel logit).

"Mean over pairs from different images" weighs every image pair equally and, inside a pair,
every descriptor pair by its weights' product; with uniform weights that is the plain average.
Sums are float64 so a million images lose nothing to rounding.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from vimex_jax.errors import InputError, MismatchError


class NegativeStats(NamedTuple):
    """Running sums over negative images: count M, Σ m_a (D,) float64, Σ |m_a|² float64."""

    count: int
    sum_mean: Float[np.ndarray, " D"]
    sum_sq: float

    @classmethod
    def empty(cls, dim: int) -> NegativeStats:
        """Sums over no images, for descriptors of size ``dim``."""
        return cls(0, np.zeros(dim, np.float64), 0.0)


@jax.jit
def _image_means(spatial: Float[Array, "B P D"], weights: Float[Array, "B P"]) -> Float[Array, "B D"]:
    w = weights / jnp.sum(weights, axis=1, keepdims=True)
    return jnp.einsum("bp,bpd->bd", w, spatial.astype(jnp.float32))


def accumulate(
    stats: NegativeStats,
    spatial_batch: Float[np.ndarray, "B P D"],
    weights: Float[np.ndarray, "B P"] | None = None,
) -> NegativeStats:
    """Add B images to the running sums (call once per featurized batch).

    weights: optional non-negative per-patch weights (e.g. foreground); each image's mean is
    the weighted mean. Raises InputError on bad shapes, NaN or an image with all-zero weights,
    MismatchError when D differs from the sums'.
    """
    z = np.asarray(spatial_batch)
    if z.ndim != 3:
        raise InputError(f"spatial_batch must be (B, P, D), got shape {z.shape}")
    if z.shape[2] != stats.sum_mean.shape[0]:
        raise MismatchError(
            f"spatial_batch has D={z.shape[2]} but the statistics hold D={stats.sum_mean.shape[0]}"
        )
    if not np.isfinite(z).all():
        raise InputError("spatial_batch contains NaN or inf")
    w = np.ones(z.shape[:2], np.float32) if weights is None else np.asarray(weights, np.float32)
    if w.shape != z.shape[:2] or (w < 0).any() or (w.sum(1) <= 0).any():
        raise InputError(
            f"weights must be (B, P) = {z.shape[:2]}, non-negative, not all zero per image"
        )
    if z.shape[0] == 0:
        return stats
    m = np.asarray(_image_means(z, w), np.float64)
    return NegativeStats(
        stats.count + z.shape[0],
        stats.sum_mean + m.sum(0),
        float(stats.sum_sq + np.sum(m * m)),
    )


def merge(a: NegativeStats, b: NegativeStats) -> NegativeStats:
    """Sums over the union of two disjoint image sets (shards, resumed builds)."""
    if a.sum_mean.shape != b.sum_mean.shape:
        raise MismatchError(
            f"cannot merge statistics of D={a.sum_mean.shape[0]} and D={b.sum_mean.shape[0]}"
        )
    return NegativeStats(a.count + b.count, a.sum_mean + b.sum_mean, float(a.sum_sq + b.sum_sq))


def c_mean(stats: NegativeStats) -> float:
    """Mean ``z·z'`` over descriptors of two different negative images; needs M >= 2."""
    m = stats.count
    if m < 2:
        raise InputError(f"c_mean needs at least 2 negative images, the statistics hold {m}")
    total = float(np.dot(stats.sum_mean, stats.sum_mean))
    return (total - stats.sum_sq) / (m * (m - 1))


def m_bar(stats: NegativeStats) -> Float[np.ndarray, " D"]:
    """Mean over negative images of their mean spatial descriptor, (D,) float64."""
    if stats.count < 1:
        raise InputError("m_bar needs at least one negative image")
    return stats.sum_mean / stats.count


def c_part(stats: NegativeStats, part_descriptors: Float[np.ndarray, "n D"]) -> float:
    """``c_A = mean(A) · m̄`` for a part's annotated descriptors A (n, D), n >= 1."""
    a = np.asarray(part_descriptors, np.float64)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] != stats.sum_mean.shape[0]:
        raise InputError(
            f"part_descriptors must be (n >= 1, {stats.sum_mean.shape[0]}), got {a.shape}"
        )
    return float(a.mean(0) @ m_bar(stats))
