"""Class-agnostic mask proposals (paper section 3, "Class-Agnostic Segmentation").

The paper uses SAM off the shelf. We do not depend on it: :func:`from_sam` accepts exactly what
SAM's automatic mask generator returns (a list of dicts with a boolean ``segmentation``), and the
built-in :class:`DepthProposer` finds table-top objects from depth alone, in compiled JAX with a
fixed maximum count:

1. fit the dominant plane (the table) by RANSAC with a fixed number of hypotheses, refined by
   least squares on its inliers;
2. keep the points above it (between ``min_height`` and ``max_height``);
3. connect neighbouring pixels unless depth jumps, or a strong colour edge coincides with a small
   depth step (this splits touching objects without cutting a two-coloured object into its parts);
4. label connected components (min-label propagation with pointer jumping) on a grid
   downsampled by ``downsample``, and return the ``max_proposals`` largest as full-resolution
   masks;
5. optionally (``merge_distance`` > 0) join components that come within ``merge_distance`` of
   each other in 3D across a small image window: a part that occludes another part of the same
   object (a drill's barrel over its handle, a pan's rim over its handle) leaves a depth jump in
   the image where the object is continuous in space. Objects that touch are joined too, so it
   is off by default.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from vimex_jax.errors import InputError


class Proposals(NamedTuple):
    """Up to K masks, padded: masks (K, H, W) bool, valid (K,) bool, area (K,) pixels."""

    masks: Bool[Array, "K H W"]
    valid: Bool[Array, "K"]
    area: Float[Array, "K"]


class MaskProposer(Protocol):
    """Anything that maps a scene to padded mask proposals."""

    max_proposals: int

    def __call__(
        self, rgb: Array, points: Float[Array, "H W 3"], valid: Bool[Array, "H W"], key: Array
    ) -> Proposals: ...


@dataclasses.dataclass(frozen=True)
class DepthProposerConfig:
    """Settings of the depth-based proposer (metres unless stated).

    max_proposals:  K, the fixed number of mask slots.
    downsample:     components are labelled on a grid this many times coarser.
    ransac_hypotheses, plane_tolerance: RANSAC for the table plane.
    min_height, max_height: the band above the table that holds objects.
    depth_jump:     neighbours further apart than this (relative: metres per metre of depth) are
                    never connected.
    colour_edge, colour_depth_step: a colour difference above ``colour_edge`` (RGB distance in
                    [0, 1] units) cuts a link when depth also steps by ``colour_depth_step``.
    min_area:       components smaller than this (full-resolution pixels) are dropped.
    merge_distance: step 5: the largest components (``max_proposals`` of them) are joined when
                    points of the two, at most ``merge_window`` pixels apart in the
                    full-resolution image, are nearer than this in 3D (metres; 0 = off).
    merge_window:   step 5's image window radius, in full-resolution pixels.
    """

    max_proposals: int = 8
    downsample: int = 4
    ransac_hypotheses: int = 128
    plane_tolerance: float = 0.008
    min_height: float = 0.012
    max_height: float = 0.5
    depth_jump: float = 0.03
    colour_edge: float = 0.35
    colour_depth_step: float = 0.004
    min_area: int = 300
    max_label_iterations: int = 256
    merge_distance: float = 0.0
    merge_window: int = 2


class Plane(NamedTuple):
    """``normal · x + offset = height`` above the plane; the camera is on the positive side."""

    normal: Float[Array, "3"]
    offset: Float[Array, ""]


def fit_plane(points: Float[Array, "N 3"], valid: Bool[Array, "N"], key: Array,
              hypotheses: int, tolerance: float) -> Plane:
    """RANSAC plane with a fixed hypothesis count, refined by least squares on the inliers."""
    # Uniform over the valid points: the r-th valid point for r uniform in [0, count).
    # (jax.random.categorical draws a Gumbel variate per point and sample: 0.3 s at 640x480.)
    count = jnp.cumsum(valid.astype(jnp.int32))
    r = jax.random.randint(key, (hypotheses, 3), 0, jnp.maximum(count[-1], 1))
    idx = jnp.minimum(jnp.searchsorted(count, r, side="right"), points.shape[0] - 1)
    p = points[idx]  # (R, 3, 3)
    n = jnp.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = jnp.linalg.norm(n, axis=-1, keepdims=True)
    n = n / jnp.maximum(norm, 1e-12)
    d = -jnp.sum(n * p[:, 0], axis=-1)
    dist = jnp.abs(points @ n.T + d)  # (N, R)
    inliers = jnp.sum((dist < tolerance) & valid[:, None], axis=0)
    inliers = jnp.where(norm[:, 0] > 1e-9, inliers, -1)
    best = jnp.argmax(inliers)
    w = ((dist[:, best] < tolerance) & valid).astype(points.dtype)
    centroid = jnp.sum(points * w[:, None], 0) / jnp.maximum(w.sum(), 1.0)
    q = (points - centroid) * w[:, None]
    _, vecs = jnp.linalg.eigh(q.T @ q)
    normal = vecs[:, 0]
    offset = -normal @ centroid
    # Orient towards the camera (origin): height of the camera centre is the offset.
    sign = jnp.where(offset < 0, -1.0, 1.0)
    return Plane(normal * sign, offset * sign)


def connected_components(links_right: Bool[Array, "h w"], links_down: Bool[Array, "h w"],
                         active: Bool[Array, "h w"], max_iterations: int) -> Array:
    """Component labels (h, w) int32: the smallest flat index in each component, −1 inactive.

    ``links_right[i, j]`` connects (i, j)–(i, j+1), ``links_down[i, j]`` connects (i, j)–(i+1, j).
    Min-label propagation with pointer jumping; stops at convergence or ``max_iterations``.
    """
    h, w = active.shape
    big = h * w
    flat = jnp.arange(big, dtype=jnp.int32).reshape(h, w)
    labels = jnp.where(active, flat, big)

    def step(lab):
        right = jnp.where(links_right, jnp.pad(lab[:, 1:], ((0, 0), (0, 1)), constant_values=big), big)
        left = jnp.pad(jnp.where(links_right, lab, big)[:, :-1], ((0, 0), (1, 0)), constant_values=big)
        down = jnp.where(links_down, jnp.pad(lab[1:], ((0, 1), (0, 0)), constant_values=big), big)
        up = jnp.pad(jnp.where(links_down, lab, big)[:-1], ((1, 0), (0, 0)), constant_values=big)
        new = jnp.minimum(lab, jnp.minimum(jnp.minimum(right, left), jnp.minimum(down, up)))
        new = jnp.where(active, new, big)
        # Pointer jumping: a pixel adopts its label's label (labels are pixel indices).
        flat_new = new.reshape(-1)
        jumped = jnp.where(flat_new < big, flat_new[jnp.minimum(flat_new, big - 1)], big)
        return jnp.minimum(flat_new, jumped).reshape(h, w)

    def cond(state):
        lab, prev, it = state
        return jnp.any(lab != prev) & (it < max_iterations)

    def body(state):
        lab, _, it = state
        return step(lab), lab, it + 1

    labels, _, _ = jax.lax.while_loop(cond, body, (step(labels), labels, 1))
    return jnp.where(active, labels, -1)


def propose_masks(config: DepthProposerConfig, rgb, points, valid, key) -> Proposals:
    """The depth proposer as a pure function (see the module docstring); jit-able, config static."""
    f = config.downsample
    h, w = valid.shape
    hs, ws = h // f, w // f
    pts = points[: hs * f : f, : ws * f : f]
    val = valid[: hs * f : f, : ws * f : f] & jnp.all(jnp.isfinite(pts), axis=-1)
    pts = jnp.where(val[..., None], pts, 0.0)
    col = rgb[: hs * f, : ws * f].astype(jnp.float32).reshape(hs, f, ws, f, 3).mean((1, 3)) / 255.0

    plane = fit_plane(pts.reshape(-1, 3), val.reshape(-1), key,
                      config.ransac_hypotheses, config.plane_tolerance)
    height = pts @ plane.normal + plane.offset
    active = val & (height > config.min_height) & (height < config.max_height)

    z = pts[..., 2]

    def link(a_sl, b_sl):
        dz = jnp.abs(z[a_sl] - z[b_sl])
        dc = jnp.linalg.norm(col[a_sl] - col[b_sl], axis=-1)
        scale = jnp.maximum(z[a_sl], 1e-3)
        cut = (dz > config.depth_jump * scale) | (
            (dc > config.colour_edge) & (dz > config.colour_depth_step * scale))
        return active[a_sl] & active[b_sl] & ~cut

    right = jnp.pad(link((slice(None), slice(0, -1)), (slice(None), slice(1, None))), ((0, 0), (0, 1)))
    down = jnp.pad(link((slice(0, -1), slice(None)), (slice(1, None), slice(None))), ((0, 1), (0, 0)))
    labels = connected_components(right, down, active, config.max_label_iterations)

    n = hs * ws
    sizes = jax.ops.segment_sum(jnp.ones(n), jnp.where(labels.reshape(-1) >= 0, labels.reshape(-1), n),
                                num_segments=n + 1)[:n] * (f * f)
    top_sizes, top_labels = jax.lax.top_k(sizes, config.max_proposals)
    keep = top_sizes >= config.min_area

    # Full resolution: nearest-upsampled labels, refined by the full-resolution height test.
    full_height = jnp.where(valid, points @ plane.normal + plane.offset, -jnp.inf)
    full_active = valid & (full_height > config.min_height) & (full_height < config.max_height)
    lab_full = jnp.full((h, w), -1, jnp.int32)
    lab_full = lab_full.at[: hs * f, : ws * f].set(jnp.repeat(jnp.repeat(labels, f, 0), f, 1))
    lab_full = jnp.where(full_active, lab_full, -1)
    if config.merge_distance > 0:
        groups = merge_groups(lab_full, top_labels, keep, points, config.merge_distance, config.merge_window)
    else:
        groups = jnp.eye(config.max_proposals, dtype=bool)
    members = (lab_full[None] == top_labels[:, None, None]) & keep[:, None, None]  # (K, H, W)
    # A group is emitted once, in the slot of its first (largest) member.
    first = jnp.argmax(groups, axis=1) == jnp.arange(config.max_proposals)
    masks = jnp.einsum("kj,jhw->khw", groups.astype(jnp.int32), members.astype(jnp.int32)) > 0
    masks = masks & full_active[None] & (first & keep)[:, None, None]
    area = masks.sum((1, 2)).astype(jnp.float32)
    return Proposals(masks, keep & first & (area > 0), area)


def merge_groups(labels: Array, top_labels: Array, keep: Array, points: Float[Array, "h w 3"],
                 distance: float, window: int) -> Bool[Array, "K K"]:
    """Which of the K components (``top_labels``, ``keep``) belong together (step 5): (K, K)
    bool, reflexive and transitive; ``groups[k, j]`` when j is joined to k. ``labels`` (h, w)
    are component labels (−1 where none) and ``points`` their 3D points."""
    k_n = top_labels.shape[0]
    member = (labels[..., None] == top_labels) & keep & (labels[..., None] >= 0)  # (h, w, K)
    onehot = member.astype(jnp.float32)
    h, w = labels.shape
    adj = jnp.zeros((k_n, k_n), jnp.float32)
    pad = ((window, window), (window, window), (0, 0))
    onehot_p, points_p = jnp.pad(onehot, pad), jnp.pad(points, pad)
    for dy in range(0, window + 1):
        for dx in range(-window, window + 1):
            if dy == 0 and dx <= 0:
                continue
            other = onehot_p[window + dy : window + dy + h, window + dx : window + dx + w]
            near = jnp.sum((points - points_p[window + dy : window + dy + h, window + dx : window + dx + w]) ** 2, -1)
            close = (near < distance * distance).astype(jnp.float32)[..., None]
            adj = adj + jnp.einsum("hwk,hwj->kj", onehot * close, other)
    linked = (adj + adj.T > 0) | jnp.eye(k_n, dtype=bool)
    for _ in range(max(1, (k_n - 1).bit_length())):  # transitive closure by squaring
        linked = (linked.astype(jnp.float32) @ linked.astype(jnp.float32)) > 0
    return linked


@dataclasses.dataclass(frozen=True)
class DepthProposer:
    """Table-top object proposals from an RGB-D scene; see the module docstring.

    Call with rgb (H, W, 3) uint8, camera-frame points (H, W, 3) metres and their validity
    (H, W) — ``geometry.camera.backproject`` gives both — and a PRNG key (RANSAC).
    Pure and jit-able; the engine calls :meth:`propose` inside its compiled path.
    """

    config: DepthProposerConfig = DepthProposerConfig()

    @property
    def max_proposals(self) -> int:
        return self.config.max_proposals

    def propose(self, rgb, points, valid, key) -> Proposals:
        return propose_masks(self.config, rgb, points, valid, key)

    def __call__(self, rgb, points, valid, key) -> Proposals:
        return _jit_propose(self.config, rgb, points, valid, key)


_jit_propose = jax.jit(propose_masks, static_argnums=0)


def from_sam(
    annotations: Sequence[dict] | Sequence[np.ndarray] | np.ndarray,
    image_shape: tuple[int, int],
    max_proposals: int,
) -> Proposals:
    """Masks from outside (e.g. SAM's ``SamAutomaticMaskGenerator.generate``) → padded Proposals.

    Accepts a list of dicts with a boolean ``segmentation`` (H, W) (SAM's format; other keys are
    ignored), a list of (H, W) masks, or a (K, H, W) array. The largest ``max_proposals`` masks
    are kept (SAM's order is not by size); the rest of the slots are padding.
    """
    h, w = image_shape
    masks = []
    for i, ann in enumerate(annotations):
        seg = ann.get("segmentation") if isinstance(ann, dict) else ann
        if seg is None:
            raise InputError(f"mask proposal {i} has no 'segmentation' entry")
        if isinstance(seg, dict):
            raise InputError(
                f"mask proposal {i} is RLE-encoded; run SAM with output_mode='binary_mask' "
                "or decode it with pycocotools.mask.decode first")
        seg = np.asarray(seg)
        if seg.shape != (h, w):
            raise InputError(f"mask proposal {i} has shape {seg.shape}, the image is {(h, w)}")
        masks.append(seg.astype(bool))
    order = sorted(range(len(masks)), key=lambda i: -int(masks[i].sum()))[:max_proposals]
    out = np.zeros((max_proposals, h, w), bool)
    for slot, i in enumerate(order):
        out[slot] = masks[i]
    area = out.sum((1, 2)).astype(np.float32)
    return Proposals(jnp.asarray(out), jnp.asarray(area > 0), jnp.asarray(area))
