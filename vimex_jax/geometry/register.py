"""Registration of a scanned object's surface model to one RGB-D view (shape completion).

One view shows an object's near side only. The task description already holds the object's
scanned mesh (section A.3.1 builds the memory from it); registered to the scene, its surface
says which hidden voxels are solid and which are empty space, so a grasp's far finger can be
tested against the far side it will actually meet.

:func:`register` is multi-start ICP with fixed shapes. A fixed set of start rotations is each
refined by trimmed point-to-plane ICP (Chen and Medioni 1992; the small-angle Gauss-Newton step
of Low 2004): every scene point is matched to its nearest camera-facing model point, since a
view sees only part of the model, first a screening of every start against a sparse subsample,
then, for the best starts, against a coarse subsample, and for the best few of those against
all of it. A fit is scored by how well the scene points lie on the model and
how few model points sit where the camera saw empty space (in front of the observed depth).
Everything is batched over the start rotations: no host round trip, no data-dependent shapes.

An object standing on the table rests on one of a few sides. Part of the starts therefore
stand the scan on each of its steadiest sides (planes of its convex hull over which its
centroid stands, found once per scan by :func:`~vimex_jax.geometry.starts.scan_rest_sides`),
turned in even steps about the table's normal; the rest stay evenly spread over all rotations, for an object that leans on
another or rests on a side the scan's hull does not show.

The fit is rigid by default: the scan is the object. ``RegisterConfig.scale_range`` also lets
it stretch the scan along the scan's own three axes (three more unknowns in the same
Gauss-Newton step), so the scan of one instance can be fitted to another instance of other
proportions, and its hidden side and contacts used there as far as its shape resembles it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from vimex_jax.errors import InputError
from vimex_jax.geometry import camera, se3
from vimex_jax.geometry.starts import REST_SIDES, RestSides, rest_starts, start_rotations


class ShapeModel(NamedTuple):
    """Surface samples of a scanned object in its own frame (metres), padded.

    points:  (M, 3) surface points.
    normals: (M, 3) outward unit normals.
    areas:   (M,) surface area each point stands for (m²; they sum to the surface's area).
    valid:   (M,) False for padding.
    """

    points: Float[Array, "M 3"]
    normals: Float[Array, "M 3"]
    areas: Float[Array, "M"]
    valid: Bool[Array, "M"]


class Registration(NamedTuple):
    """The best start's result. The model → camera map is ``x ↦ R (scale ⊙ m) + t``
    (:func:`place`): the scan stretched along its own axes, then moved by ``pose``.

    pose:      (4, 4) rigid model → camera (R, t).
    inliers:   () share of the scene points within ``RegisterConfig.inlier_distance`` of the model.
    violation: () share of the model points the camera would have seen in front of the observed
               depth (they contradict the view).
    ok:        () whether the fit passes both thresholds; a failed fit must not be used.
    scale:     (3,) the scan's stretch along its own x, y, z axes; all 1 for a rigid fit
               (``RegisterConfig.scale_range`` 0).
    """

    pose: Float[Array, "4 4"]
    inliers: Float[Array, ""]
    violation: Float[Array, ""]
    ok: Bool[Array, ""]
    scale: Float[Array, "3"]


@dataclasses.dataclass(frozen=True)
class RegisterConfig:
    """Static settings of :func:`register` (metres).

    starts:           start rotations (:func:`start_rotations`: a fixed, evenly spread set).
    rest_starts:      when the object stands on the ``support`` plane, this many of the
                      ``starts`` are instead the scan resting on one of its ``REST_SIDES``
                      steadiest sides (``geometry.starts.scan_rest_sides``), turned in even
                      steps about the plane's normal: an object on a table rests on a side, so these
                      starts lie near the truth. The rest of the starts stay evenly spread
                      (an object leaning on another, or on a side the scan's samples miss).
                      A multiple of ``REST_SIDES``; 0 seeds none.
    screen:           when fewer than ``starts``, every start first runs the coarse iterations
                      rigidly against half the coarse points and half the scene points, and only
                      the ``screen`` best rotations start the coarse fits (a quarter of the work
                      per start). A start that only a stretch makes good can drop out;
                      ``screen = starts`` searches from every start.
    scene_points:     scene points drawn from the object's mask (with replacement).
    coarse_points, coarse_iterations: every start first runs this many ICP iterations against
                      about this many model points (an even subsample);
    keep:             the best ``keep`` coarse fits then run ``iterations`` more against the
                      whole model (the first third of them against an even subsample of about
                      ``refine_points`` samples; 0: all), and the best of those is the result.
                      In the screening, the coarse fits and this refinement alike, only the
                      best quarter of the fits (at least ``screen``, ``keep`` and 1) run the
                      last two thirds of the stage's iterations.
    trim_start, trim_end: correspondences farther than this are ignored; the cut shrinks
                      geometrically from the first to the second over the iterations.
    inlier_distance:  a scene point within this of the model counts as explained.
    free_space_tolerance: a model point this far in front of the observed depth contradicts it.
    min_inliers, max_violation: the fit is accepted when both hold. A stretched scan of one
                      instance fitted to another sticks out where the other is smaller (a
                      longer barrel, a wider rim), so some violation is allowed; a scan of
                      another object or a wrong orientation sticks out far more
                      (``docs/presets.md`` says how the default was chosen).
    violation_weight: score = (1 - inliers) + violation_weight · violation.
    scale_range:      0 fits the scan rigidly: it is the object itself. r > 0 also fits a stretch
                      of the scan along each of its own axes, within [1/(1+r), 1+r], so one
                      instance's scan can stand for another of other proportions (a taller
                      mug, a wider pan). The thresholds judge the stretched fit as they judge
                      a rigid one.
    support_points, support_weight, support_reach: an object standing on the ``support``
                      plane given to :func:`register` (its lowest seen point within
                      ``support_reach`` of it) touches it: the ``support_points`` lowest model
                      points are pulled onto the plane by pairs that carry ``support_weight``
                      of the scene pairs' weight together, and a fit whose lowest point is off
                      the plane by g > ``inlier_distance`` scores ``support_weight · (g −
                      inlier_distance) / trim_end`` worse. A view seen from above shows a tall
                      object's rim and inner wall better than its foot, and a stretched scan
                      fitted to them alone settles short of the table; the contact holds it
                      down. ``support_weight`` 0 leaves the plane out.
    """

    starts: int = 192
    rest_starts: int = 128
    screen: int = 64
    scene_points: int = 256
    coarse_points: int = 256
    coarse_iterations: int = 8
    keep: int = 8
    iterations: int = 24
    trim_start: float = 0.03
    trim_end: float = 0.006
    inlier_distance: float = 0.003
    free_space_tolerance: float = 0.01
    min_inliers: float = 0.8
    max_violation: float = 0.1
    violation_weight: float = 2.0
    scale_range: float = 0.0
    support_points: int = 16
    support_weight: float = 0.25
    support_reach: float = 0.02
    refine_points: int = 2048

    def __post_init__(self):
        counts = (self.starts, self.screen, self.scene_points, self.coarse_points, self.coarse_iterations, self.keep,
                  self.iterations, self.support_points)
        if min(counts) < 1:
            raise InputError(
                "RegisterConfig starts, screen, scene_points, coarse_points, coarse_iterations, keep, iterations "
                f"and support_points must be >= 1, got {counts}"
            )
        if not (0 <= self.rest_starts < self.starts and self.rest_starts % REST_SIDES == 0):
            raise InputError(f"RegisterConfig rest_starts must be a multiple of {REST_SIDES} in [0, starts), "
                             f"got {self.rest_starts} with starts {self.starts}")
        if int(self.refine_points) != self.refine_points or self.refine_points < 0:
            raise InputError("RegisterConfig refine_points must be an integer >= 0 (0: every sample), "
                             f"got {self.refine_points}")
        if not 0 <= self.scale_range <= 1:
            raise InputError(f"RegisterConfig scale_range must lie in [0, 1], got {self.scale_range}")
        if not (self.support_weight >= 0 and self.support_reach >= 0):
            raise InputError("RegisterConfig support_weight and support_reach must be >= 0, got "
                             f"{self.support_weight}, {self.support_reach}")
        if not 0 < self.trim_end <= self.trim_start:
            raise InputError(f"RegisterConfig needs 0 < trim_end <= trim_start, got {self.trim_end}, {self.trim_start}")


def _nearest(a: Float[Array, "N 3"], b: Float[Array, "M 3"], b_ok: Bool[Array, "M"]):
    """Index of, and distance to, the nearest valid ``b`` for every ``a`` (+inf where none is).

    The squared distances are summed coordinate by coordinate (no cancellation, unlike
    ``|a|² − 2 a·b + |b|²``) and the search is one integer minimum: a non-negative float's bits
    order like the float, so with its lowest ⌈log₂ M⌉ mantissa bits replaced by the column,
    the minimum carries its own index. XLA fuses that into one pass, about twice as fast on
    CPU as an ``argmin``. Points within a relative 2^(⌈log₂ M⌉ − 23) of the nearest's squared
    distance (2⁻¹⁰ for M ≤ 8192) count as ties, broken by index; the distance is the chosen
    point's own.
    """
    m = b.shape[0]
    # (M, N): the minimum runs down the columns, element-wise across rows (faster on CPU than
    # a minimum along each row).
    d2 = sum((b[:, j, None] - a[None, :, j]) ** 2 for j in range(3))
    bits = max(int(m - 1).bit_length(), 1)
    if bits > 16:  # too few mantissa bits would be left: a plain argmin
        d2 = jnp.where(b_ok[:, None], d2, jnp.inf)
        return jnp.argmin(d2, axis=0), jnp.sqrt(jnp.min(d2, axis=0))
    low = (1 << bits) - 1
    inf = jnp.int32(0x7F800000)  # +inf's bits: its low mantissa bits are 0
    key = jnp.where(b_ok[:, None], jax.lax.bitcast_convert_type(d2, jnp.int32), inf)
    best = jnp.min((key & ~low) | jnp.arange(m, dtype=jnp.int32)[:, None], axis=0)
    idx = best & low
    dist = jnp.sqrt(jnp.sum((a - b[idx]) ** 2, axis=1))
    return idx, jnp.where((best & ~low) >= inf, jnp.inf, dist)


def _facing(placed: Float[Array, "M 3"], normals: Float[Array, "M 3"], valid: Bool[Array, "M"]) -> Bool[Array, "M"]:
    """Model points that face the camera (at the origin) in their current pose: only those can
    be what a scene point shows. Matching a seen point to the far side of a thin wall would pull
    the fit by the wall's thickness."""
    return valid & (jnp.sum(normals * placed, axis=1) < 0.0)


def free_space_violation(
    points: Float[Array, "M 3"], valid: Bool[Array, "M"], depth: Float[Array, "H W"],
    intr: camera.CameraIntrinsics, tolerance: float,
) -> Float[Array, ""]:
    """Share of the valid ``points`` (camera frame) that lie more than ``tolerance`` in front of
    every depth reading within a pixel of their projection: the camera saw past them. (The
    nearest pixel alone would flag the model's own outline, which projects onto background
    half the time.)"""
    return _violation(points, valid, nearest_readings(depth), intr, tolerance)


def nearest_readings(depth: Float[Array, "H W"]) -> Float[Array, "H W"]:
    """The nearest depth reading within one pixel of every pixel (+inf where there is none)."""
    readings = jnp.where(jnp.isfinite(depth) & (depth > 0), depth, jnp.inf)
    return jax.lax.reduce_window(readings, jnp.inf, jax.lax.min, (3, 3), (1, 1), "SAME")


def _violation(points, valid, nearest, intr, tolerance):
    """:func:`free_space_violation` against a :func:`nearest_readings` image."""
    uv, z = camera.project(intr, points)
    h, w = nearest.shape
    col = jnp.floor(uv[:, 0]).astype(jnp.int32)
    row = jnp.floor(uv[:, 1]).astype(jnp.int32)
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    seen = nearest[jnp.clip(row, 0, h - 1), jnp.clip(col, 0, w - 1)]
    bad = valid & inside & jnp.isfinite(seen) & (z < seen - tolerance)
    return jnp.sum(bad) / jnp.maximum(jnp.sum(valid), 1)


def place(model: ShapeModel, pose: Float[Array, "4 4"], scale: Float[Array, "3"] | None = None):
    """The model's points and outward unit normals in the camera frame: ``R (scale ⊙ m) + t``
    (normals by the inverse transpose, ``R (n / scale)`` normalised)."""
    rot, trans = pose[:3, :3], pose[:3, 3]
    if scale is None:
        return model.points @ rot.T + trans, model.normals @ rot.T
    normals = (model.normals / scale) @ rot.T
    normals = normals / jnp.maximum(jnp.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return (model.points * scale) @ rot.T + trans, normals


def _plane_step(placed, normals, scene, weight, stretch=None):
    """One damped Gauss-Newton step of point-to-plane ICP: the small motion (ω, v) of the
    placed model, and with ``stretch`` (S, 3) (each pair's ∂p/∂ log scale, projected on the
    normal) its log-scale change σ, minimising ``Σ w ((p + ω × p + v + stretch·σ − q) · n)²``
    over the matched pairs."""
    a = jnp.concatenate([jnp.cross(placed, normals), normals] + ([] if stretch is None else [stretch]), axis=1)
    r = jnp.sum((placed - scene) * normals, axis=1)
    k = a.shape[1]
    lhs = (a * weight[:, None]).T @ a + 1e-6 * jnp.sum(weight) * jnp.eye(k) + 1e-12 * jnp.eye(k)
    x = -jnp.linalg.solve(lhs, (a * weight[:, None]).T @ r)
    omega, v = x[:3], x[3:6]
    angle = jnp.linalg.norm(omega)
    rot = se3.rotation_about_axis(omega / jnp.maximum(angle, 1e-12), angle)
    return rot, v, x[6:]


def _lowest(placed: Float[Array, "M 3"], valid: Bool[Array, "M"], plane: Float[Array, "4"], count: int):
    """Indices and heights above ``plane`` of the ``count`` lowest valid placed points."""
    height = jnp.where(valid, placed @ plane[:3] + plane[3], jnp.inf)
    neg, idx = jax.lax.top_k(-height, min(count, placed.shape[0]))
    return idx, -neg


def _icp(model: ShapeModel, scene: Float[Array, "S 3"], scene_ok: Bool[Array, "S"], rot, trans, log_scale,
         iterations: int, trim_start: float, trim_end: float, scale_range: float,
         plane: Float[Array, "4"] | None = None, support_points: int = 16, support_weight=0.0):
    """Trimmed point-to-plane ICP from (rot, trans, log_scale); the trim shrinks geometrically.
    The scale moves only when ``scale_range`` > 0 and stays within ``[1/(1+r), 1+r]`` per axis;
    it stretches ``model`` about its own origin (the caller centres it). With a support
    ``plane`` (and ``support_weight`` > 0) the ``support_points`` lowest model points are also
    paired with their feet on it."""
    ratio = (trim_end / trim_start) ** (1.0 / max(iterations - 1, 1))
    limit = float(np.log1p(scale_range))

    def step(k, carry):
        rot, trans, log_scale = carry
        scale = jnp.exp(log_scale) if scale_range > 0 else None
        placed, normals = place(model, se3.pose(rot, trans), scale)
        idx, dist = _nearest(scene, placed, _facing(placed, normals, model.valid))
        weight = (scene_ok & (dist < trim_start * ratio**k)).astype(jnp.float32)
        # p = R (s ⊙ m) + t: ∂p/∂ log s_j = R_j s_j m_j, and its normal component is
        # s_j m_j (Rᵀ n)_j.
        stretch = None if scale is None else (model.points[idx] * scale) * (normals[idx] @ rot)
        src, nrm, dst = placed[idx], normals[idx], scene
        if plane is not None:  # a zero support_weight pairs nothing
            low, height = _lowest(placed, model.valid, plane, support_points)
            found = jnp.isfinite(height)
            height = jnp.where(found, height, 0.0)
            n_plane = jnp.broadcast_to(plane[:3], (low.shape[0], 3))
            src = jnp.concatenate([src, placed[low]])
            nrm = jnp.concatenate([nrm, n_plane])
            dst = jnp.concatenate([dst, placed[low] - height[:, None] * n_plane])
            pull = support_weight * jnp.sum(weight) / low.shape[0] * found
            weight = jnp.concatenate([weight, pull.astype(weight.dtype)])
            if stretch is not None:
                stretch = jnp.concatenate([stretch, (model.points[low] * scale) * (n_plane @ rot)])
        d_rot, d_trans, d_log = _plane_step(src, nrm, dst, weight, stretch)
        if scale is not None:
            log_scale = jnp.clip(log_scale + d_log, -limit, limit)
        return d_rot @ rot, d_rot @ trans + d_trans, log_scale

    return jax.lax.fori_loop(0, iterations, step, (rot, trans, log_scale))


def fit_scores(
    model: ShapeModel, pose: Float[Array, "4 4"], scene: Float[Array, "S 3"], scene_ok: Bool[Array, "S"],
    nearest: Float[Array, "H W"], intr: camera.CameraIntrinsics, config: RegisterConfig,
    scale: Float[Array, "3"] | None = None,
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """(inliers, violation) of ``pose`` and ``scale`` (see :class:`Registration`), with
    ``nearest`` the view's :func:`nearest_readings` (computed once per registration, not per
    fit). A scene point is explained when its nearest model point is within ``2 · trim_end``
    and its distance to that point's tangent plane within ``inlier_distance`` (a sampled
    surface is judged by its planes, not its samples)."""
    placed, normals = place(model, pose, scale)
    idx, dist = _nearest(scene, placed, _facing(placed, normals, model.valid))
    plane = jnp.abs(jnp.sum((scene - placed[idx]) * normals[idx], axis=1))
    explained = scene_ok & (dist < 2.0 * config.trim_end) & (plane < config.inlier_distance)
    inliers = jnp.sum(explained) / jnp.maximum(jnp.sum(scene_ok), 1)
    return inliers, _violation(placed, model.valid, nearest, intr, config.free_space_tolerance)


def subsample(model: ShapeModel, count: int) -> ShapeModel:
    """Every k-th point of ``model``, k = ``M // count`` (static; at least 1), each standing for k
    times the area. ``memory.shape_model``'s samples are stratified by area in order, so every
    k-th one is an even subsample of the surface."""
    step = max(1, model.points.shape[0] // int(count))
    if step == 1:
        return model
    return ShapeModel(model.points[::step], model.normals[::step], model.areas[::step] * step, model.valid[::step])


def register(
    model: ShapeModel,
    depth: Float[Array, "H W"],
    mask: Bool[Array, "H W"],
    intr: camera.CameraIntrinsics,
    key: PRNGKeyArray,
    config: RegisterConfig = RegisterConfig(),
    support: Float[Array, "4"] | None = None,
    sides: RestSides | None = None,
) -> Registration:
    """Register ``model`` to the object under ``mask`` in the depth image (module docstring).

    Each start rotation places the model's centroid on the masked points' centroid, pushed back
    along the viewing ray by the model's RMS radius over two (the view sees the near side).
    ``support``: optional (4,) plane ``(n, offset)`` the objects stand on, camera on its positive
    side (a zero normal is no plane); an object whose lowest seen point comes within
    ``config.support_reach`` of it is fitted touching it (:class:`RegisterConfig`), and
    ``config.rest_starts`` of its starts stand on the model's ``sides``
    (:func:`~vimex_jax.geometry.starts.scan_rest_sides`, which the task's arrays keep; None:
    every start evenly spread).
    Pure and fixed-shape; ``ok`` is False when no fit passes (an empty mask included).
    """
    pts = camera.backproject(depth, intr, mask)
    flat, ok = pts.points.reshape(-1, 3), pts.valid.reshape(-1)
    n_ok = jnp.sum(ok)
    pick = jax.random.choice(key, flat.shape[0], (config.scene_points,), p=ok / jnp.maximum(n_ok, 1))
    scene, scene_ok = flat[pick], ok[pick] & (n_ok > 0)

    w_model = model.valid.astype(jnp.float32)
    c_model = (w_model @ model.points) / jnp.maximum(jnp.sum(w_model), 1.0)
    radius = jnp.sqrt((w_model @ jnp.sum((model.points - c_model) ** 2, 1)) / jnp.maximum(jnp.sum(w_model), 1.0))
    c_scene = (scene_ok.astype(jnp.float32) @ scene) / jnp.maximum(jnp.sum(scene_ok), 1)
    ray = c_scene / jnp.maximum(jnp.linalg.norm(c_scene), 1e-9)
    nearest = nearest_readings(depth)

    # The fit runs on the model centred on its centroid, so a stretch keeps the centroid in
    # place; the result is moved back to the model's own frame.
    centred = model._replace(points=model.points - c_model)
    coarse = subsample(centred, config.coarse_points)
    mid = 0.5 * (config.trim_start + config.trim_end)

    plane, support_weight = None, 0.0
    if support is not None and config.support_weight > 0:
        plane = jnp.asarray(support, jnp.float32)
        seen_low = jnp.min(jnp.where(scene_ok, scene @ plane[:3] + plane[3], jnp.inf))
        rests = (jnp.linalg.norm(plane[:3]) > 0) & (seen_low <= config.support_reach)
        support_weight = jnp.where(rests, config.support_weight, 0.0)

    def attempt(stages, scene, scene_ok, rot, trans, log_scale, scale_range):
        for m, iterations, trim_start, trim_end in stages:  # (model, iterations, trims) in turn
            rot, trans, log_scale = _icp(m, scene, scene_ok, rot, trans, log_scale, iterations, trim_start, trim_end,
                                         scale_range, plane, config.support_points, support_weight)
        m = stages[-1][0]  # scored against the last stage's model
        scale = jnp.exp(log_scale) if scale_range > 0 else None
        inliers, violation = fit_scores(m, se3.pose(rot, trans), scene, scene_ok, nearest, intr, config, scale)
        score = (1.0 - inliers) + config.violation_weight * violation
        if plane is not None:
            placed, _ = place(m, se3.pose(rot, trans), scale)
            _, height = _lowest(placed, m.valid, plane, 1)
            gap = jnp.where(jnp.isfinite(height[0]), jnp.abs(height[0]), 0.0)
            score = score + support_weight * jnp.maximum(gap - config.inlier_distance, 0.0) / config.trim_end
        return rot, trans, log_scale, inliers, violation, score

    def fits(stages, rot, trans, log_scale, points, scale_range):
        return jax.vmap(lambda r, t, s: attempt(stages, scene[:points], scene_ok[:points], r, t, s, scale_range))(
            rot, trans, log_scale)

    def pruned(m, iterations, trim_start, trim_end, going, rot, trans, log_scale, points, scale_range, first=None):
        """``iterations`` ICP iterations against ``m`` from every start, the trim shrinking from
        ``trim_start`` to ``trim_end``; a third of the way through only the ``going`` best fits
        go on (successive halving: by then a fit that will not win is plainly behind, or a
        copy of a better one). ``first``: the model that third runs against, when not ``m``
        (an even subsample of it). Returns the survivors' :func:`fits` and their indices among
        the starts."""
        top, n1 = jnp.arange(rot.shape[0]), iterations // 3
        if n1 and going < rot.shape[0]:
            ratio = (trim_end / trim_start) ** (1.0 / max(iterations - 1, 1))
            rot, trans, log_scale, *_, score = fits([(m if first is None else first, n1, trim_start,
                                                      trim_start * ratio ** (n1 - 1))], rot, trans, log_scale, points,
                                                    scale_range)
            top = jax.lax.top_k(-score, going)[1]
            rot, trans, log_scale = rot[top], trans[top], log_scale[top]
            iterations, trim_start = iterations - n1, trim_start * ratio**n1
        return fits([(m, iterations, trim_start, trim_end)], rot, trans, log_scale, points, scale_range), top

    rots = jnp.asarray(start_rotations(config.starts))
    if plane is not None and config.rest_starts and sides is not None:
        # Resting on the plane: part of the starts stand on the scan's steadiest sides.
        up = plane[:3] / jnp.maximum(jnp.linalg.norm(plane[:3]), 1e-12)
        seeded, found = rest_starts(sides, up, config.rest_starts)
        spread = jnp.asarray(start_rotations(config.starts - config.rest_starts))
        # A side the scan does not have gives its place to more evenly spread starts (a second
        # spiral, turned 1 rad off the first); an object off the plane keeps the spiral of all.
        more = jnp.asarray(start_rotations(config.rest_starts)) @ se3.rotation_about_axis(
            jnp.full(3, 3.0 ** -0.5), 1.0)
        mixed = jnp.concatenate([spread, jnp.where(found[:, None, None], seeded, more)])
        rots = jnp.where(support_weight > 0, mixed, rots)
    trans0 = jnp.broadcast_to(c_scene + 0.5 * radius * ray, (config.starts, 3))
    log0 = jnp.zeros((config.starts, 3))
    if config.screen < config.starts:
        # Screening: every start runs the coarse iterations rigidly on half the points, and only
        # the rotations of the ``screen`` best start the coarse fits.
        (*_, score), top = pruned(subsample(centred, max(config.coarse_points // 2, 1)), config.coarse_iterations,
                                  config.trim_start, mid, max(config.starts // 4, config.screen), rots, trans0, log0,
                                  max(config.scene_points // 2, 1), 0.0)
        top = top[jax.lax.top_k(-score, config.screen)[1]]
        rots, trans0, log0 = rots[top], trans0[top], log0[top]

    # With a scale range every start is tried both rigid and stretched, and the best few of
    # both sets go on. A scan of another size needs the stretch to find its orientation at all;
    # the scanned object itself is found best rigidly (a free stretch lets a wrong start score
    # nearly as well).
    coarse_fits = [pruned(coarse, config.coarse_iterations, config.trim_start, mid,
                          max(rots.shape[0] // 4, config.keep), rots, trans0, log0, config.scene_points, r)[0]
                   for r in ([0.0, config.scale_range] if config.scale_range > 0 else [0.0])]
    rot, trans, log_scale, _, _, score = (jnp.concatenate(parts) for parts in zip(*coarse_fits))
    _, top = jax.lax.top_k(-score, min(config.keep, score.shape[0]))
    (rot, trans, log_scale, inliers, violation, score), _ = pruned(
        centred, config.iterations, mid, config.trim_end, max(top.shape[0] // 4, 1), rot[top], trans[top],
        log_scale[top], config.scene_points, config.scale_range,
        subsample(centred, config.refine_points) if config.refine_points else None)
    best = jnp.argmin(score)
    scale = jnp.exp(log_scale[best])
    accepted = (n_ok > 0) & jnp.any(model.valid) & (inliers[best] >= config.min_inliers) & (violation[best] <= config.max_violation)
    # R (s ⊙ (m − c)) + t = R (s ⊙ m) + (t − R (s ⊙ c)).
    pose = se3.pose(rot[best], trans[best] - rot[best] @ (scale * c_model))
    return Registration(pose, inliers[best], violation[best], accepted, scale)


def inside_model(
    model: ShapeModel, pose: Float[Array, "4 4"], points: Float[Array, "V 3"], chunk: int = 512,
    scale: Float[Array, "3"] | None = None,
) -> Bool[Array, "V"]:
    """Whether each camera-frame point is inside the posed model: its winding number over the
    oriented surface samples, ``w(x) = Σ a_i n_i·(p_i − x) / (4π ‖p_i − x‖³)``, exceeds ½
    (Barill et al. 2018, the direct sum). 1 inside a closed surface, 0 outside, and robust
    where a nearest-sample test is not: beyond a convex edge, across a thin wall, and inside
    interpenetrating components (where it counts 2). The distance is floored at the radius of
    a sample's own disc, so a point on the surface does not blow up the sum. A stretched fit
    (``scale``) is tested in the model's frame: inside and outside survive any invertible
    linear map, so the points are mapped back, ``(Rᵀ (x − t)) / scale``, not the samples.
    :class:`InsideGrid` answers the same for many points at once from a table."""
    return _winding(model, _to_model(pose, points, scale), chunk) > 0.5


def _to_model(pose, points, scale):
    """Camera-frame points in the model's own frame: ``(Rᵀ (x − t)) / scale``."""
    local = (points - pose[:3, 3]) @ pose[:3, :3]
    return local if scale is None else local / scale


def _winding(model: ShapeModel, points: Float[Array, "V 3"], chunk: int = 512) -> Float[Array, "V"]:
    """The model's winding number at model-frame ``points`` (:func:`inside_model`)."""
    weight = jnp.where(model.valid, model.areas, 0.0) / (4.0 * jnp.pi)
    normals = weight[:, None] * model.normals
    floor2 = jnp.maximum(model.areas, 1e-12) / jnp.pi
    n = points.shape[0]
    pad = -n % chunk
    blocks = jnp.pad(points, ((0, pad), (0, 0))).reshape(-1, chunk, 3)

    def one(block):
        # Coordinate by coordinate and through rsqrt: XLA:CPU fuses this into one pass over
        # (chunk, M), twenty times faster than a norm over a trailing axis of 3.
        d = [model.points[None, :, j] - block[:, j, None] for j in range(3)]
        inv = jax.lax.rsqrt(jnp.maximum(d[0] ** 2 + d[1] ** 2 + d[2] ** 2, floor2[None, :]))
        dot = d[0] * normals[None, :, 0] + d[1] * normals[None, :, 1] + d[2] * normals[None, :, 2]
        return jnp.sum(dot * inv * inv * inv, axis=1)

    return jax.lax.map(one, blocks).reshape(-1)[:n]


#: Nodes per axis of an :class:`InsideGrid` (``INSIDE_NODES``³ winding numbers per scan).
INSIDE_NODES = 64
#: A scan's :class:`InsideGrid` sums the winding number over an even subsample of about this
#: many of its samples (:func:`subsample`): inside and outside need far fewer than the fit and
#: the contacts (against a mesh's own occupancy, 2048 of 8192 samples agree as well as all).
INSIDE_SAMPLES = 2048
# Nodes of margin outside the scan's box on each side: the winding number has fallen to about 0
# there, so interpolating towards the box's edge reads "outside".
_INSIDE_MARGIN = 2


class InsideGrid(NamedTuple):
    """A scan's winding number (:func:`inside_model`) tabulated on a regular grid of nodes over
    its box in its own frame (:func:`winding_grid`), so that a fitted scan says which of many
    points are inside it with one trilinear lookup per point (:func:`inside_grid`) instead of
    a sum over its samples.

    origin:  (3,) the first node, model frame (metres).
    spacing: (3,) the distance between nodes along each axis.
    winding: (G, G, G) the winding number at every node; all 0 for a scan without samples.
    """

    origin: Float[Array, "3"]
    spacing: Float[Array, "3"]
    winding: Float[Array, "G G G"]


def winding_grid(model: ShapeModel, nodes: int = INSIDE_NODES, chunk: int = 512) -> InsideGrid:
    """The :class:`InsideGrid` of ``model``: ``nodes`` per axis over the valid samples' box
    grown by ``_INSIDE_MARGIN`` spacings on each side. Built once per scan, when the task
    receives it (:func:`scan_inside_grid`); pure and jit-able. Raises InputError for fewer than
    ``2 · _INSIDE_MARGIN + 2`` nodes."""
    if int(nodes) != nodes or nodes < 2 * _INSIDE_MARGIN + 2:
        raise InputError(f"an InsideGrid needs an integer of at least {2 * _INSIDE_MARGIN + 2} nodes per axis, got {nodes}")
    lo = jnp.min(jnp.where(model.valid[:, None], model.points, jnp.inf), axis=0)
    hi = jnp.max(jnp.where(model.valid[:, None], model.points, -jnp.inf), axis=0)
    some = jnp.any(model.valid)
    lo, hi = jnp.where(some, lo, 0.0), jnp.where(some, hi, 0.0)
    spacing = jnp.maximum(hi - lo, 1e-6) / (nodes - 1 - 2 * _INSIDE_MARGIN)
    origin = lo - _INSIDE_MARGIN * spacing
    axes = [origin[j] + spacing[j] * jnp.arange(nodes, dtype=jnp.float32) for j in range(3)]
    at = jnp.stack(jnp.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return InsideGrid(origin, spacing, _winding(model, at, chunk).reshape(nodes, nodes, nodes))


def scan_inside_grid(model: ShapeModel) -> InsideGrid:
    """The :class:`InsideGrid` of a scan's samples (host arrays in, NumPy arrays out; about
    0.35 s on two CPU cores): :func:`winding_grid` of an even subsample of ``INSIDE_SAMPLES``.
    The task keeps it with the scan (``TaskDescription.set_shape``)."""
    return InsideGrid(*(np.asarray(a) for a in _scan_grid(jax.tree.map(jnp.asarray, model))))


@jax.jit
def _scan_grid(model: ShapeModel) -> InsideGrid:
    return winding_grid(subsample(model, INSIDE_SAMPLES))


def inside_grid(
    grid: InsideGrid, pose: Float[Array, "4 4"], points: Float[Array, "V 3"], scale: Float[Array, "3"] | None = None,
) -> Bool[Array, "V"]:
    """:func:`inside_model` read from a scan's :class:`InsideGrid`: the points mapped back into
    the scan's frame (``scale`` a fit's stretch), the winding number interpolated trilinearly
    between the nodes, inside where it exceeds ½; every point beyond the grid is outside. It
    agrees with the direct sum away from the surface; within about a node spacing of it the
    two may differ."""
    g = jnp.asarray(grid.winding.shape)
    u = (_to_model(pose, points, scale) - grid.origin) / grid.spacing
    within = jnp.all((u >= 0) & (u <= g - 1), axis=1)
    base = jnp.clip(jnp.floor(u), 0, g - 2).astype(jnp.int32)
    f = jnp.clip(u - base, 0.0, 1.0)
    value = jnp.zeros(points.shape[0], grid.winding.dtype)
    for corner in range(8):
        bits = [(corner >> j) & 1 for j in range(3)]
        idx = [base[:, j] + bits[j] for j in range(3)]
        w = 1.0
        for j in range(3):
            w = w * (f[:, j] if bits[j] else 1.0 - f[:, j])
        value = value + w * grid.winding[idx[0], idx[1], idx[2]]
    return within & (value > 0.5)
