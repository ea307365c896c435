"""Grasps carried by a registered scan: antipodal pairs sampled on the scan, posed by the fit.

When the task holds an object's scan, its grasps can be planned on the scan itself instead of
on one view. At describe time :func:`antipodal_candidates` samples pairs of surface points
whose normals oppose within the pads' friction cone (a ray from each sample into the solid,
leaning off its inward normal within half the cone, to where it leaves), each approached along
the direction about its closing axis in which the object reaches least far back behind the
contacts. They are kept with the scan (:attr:`vimex_jax.scan.Scan.grasps`), gripper-agnostic:
two contacts and an approach.

At run time :func:`posed_grasps` moves them with the detection's registration (the stretch
included, :func:`~vimex_jax.geometry.register.place`) and builds each one's gripper pose and
opening for the engine's gripper, the contacts near the fingertips. :func:`carried_geometry`
drops those the gripper cannot take (near a seen point or below the support plane at the grasp
or on its way in, an opening past the gripper's), as does a posed scan passing through the
gripper, and the scan's terms rank the rest: both pads' friction cones on the posed scan, gravity's torque against what the pads
resist and the part under both pads (:mod:`vimex_jax.grasp.contacts`). This is the memory of
section 4 holding grasps instead of distances: a fitted instance is grasped as well as it is
fitted.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from vimex_jax.errors import InputError
from vimex_jax.fields import ObjectField
from vimex_jax.grasp.gripper import collides_with_points, gripper_boxes, transform_by_axis
from vimex_jax.grasp.terms import GraspContext, GraspSample, below_support
from vimex_jax.grasp.visible import frame_pose

NEG_INF = -jnp.inf
#: Grasp candidates kept with a scan (``TaskDescription.set_shape``).
DEFAULT_CANDIDATES = 2048
# A grasp keeps at least this share of GraspConfig.clearance (as the visible routine does).
_MIN_CLEARANCE_SHARE = 0.25
# A box's eight corners, as shares of its extent along x, y, z.
_CORNERS = np.array([[(c >> j) & 1 for j in range(3)] for c in range(8)], np.float32)
# The contacts' midpoint sits this share of the finger's length behind the fingertips: a pinch
# near the pads' tips touches the least of a neighbouring part (docs/presets.md).
_TIP_SHARE = 0.1
# Approach directions tried about each closing axis, and the half-width of the slab behind the
# contacts they are judged in (about a finger's and a palm's reach), metres.
_APPROACHES = 8
_SLAB = 0.015


class CarriedGrasps(NamedTuple):
    """G antipodal grasp candidates on a scan, in the scan's frame (metres).

    contacts: (G, 2, 3) the two contact points; the closing axis runs from the first to the
              second.
    approach: (G, 3) unit approach direction (palm → object), perpendicular to the closing axis.
    valid:    (G,) False for padding.
    """

    contacts: Float[Array, "G 2 3"]
    approach: Float[Array, "G 3"]
    valid: Bool[Array, "G"]

    @classmethod
    def empty(cls, count: int) -> "CarriedGrasps":
        """``count`` padding rows (no candidate)."""
        return cls(np.zeros((count, 2, 3), np.float32), np.zeros((count, 3), np.float32), np.zeros(count, bool))

    def padded(self, count: int) -> "CarriedGrasps":
        """These candidates padded (or, past ``count``, cut) to ``count`` rows (host arrays)."""
        out = CarriedGrasps.empty(count)
        n = min(count, len(self.valid))
        for a, b in zip(out, self):
            a[:n] = np.asarray(b)[:n]
        return out


def antipodal_pairs(
    points: np.ndarray, normals: np.ndarray, valid: np.ndarray, friction: float, max_width: float,
    radius: float | None = None, chunk: int = 512, seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Every valid sample's antipodal partner: the ray from sample i into the solid (its inward
    normal ``-n_i`` leaning by up to half the friction cone, at random for a ``seed``) leaves
    it at the nearest sample j within ``radius`` of the ray whose outward normal faces along
    it. The pair is kept when both contacts lie inside the friction cone of the closing axis
    ``p_j - p_i`` (``atan(friction)``) and ``|p_j - p_i| <= max_width``.

    ``radius`` defaults to the samples' spacing, ``sqrt(area / count)`` of their bounding box's
    surface (an over-estimate on a curved object, which only widens the ray). Returns the pairs'
    sample indices ``i``, ``j`` (K,) each, into the full arrays."""
    idx = np.flatnonzero(valid)
    p = np.asarray(points, np.float32)[idx]
    n = np.asarray(normals, np.float32)[idx]
    if len(p) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    if radius is None:
        ext = np.ptp(p, axis=0)
        area = 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
        radius = float(np.sqrt(area / len(p)))
    cos_cone = np.cos(np.arctan(friction))
    # Each ray leans off the inward normal by up to half the cone, so that a round body gives
    # chords as well as diameters (a ray along the normal of a cylinder crosses its axis).
    rng = np.random.default_rng(seed)
    tilt = rng.normal(size=(len(p), 3))
    tilt -= np.sum(tilt * n, 1, keepdims=True) * n
    tilt /= np.maximum(np.linalg.norm(tilt, axis=1, keepdims=True), 1e-12)
    lean = np.tan(0.5 * np.arctan(friction)) * np.sqrt(rng.uniform(size=(len(p), 1)))
    rays = -n + lean * tilt
    rays = (rays / np.linalg.norm(rays, axis=1, keepdims=True)).astype(np.float32)
    j, found = (np.asarray(a) for a in _ray_exits(_chunked(rays, chunk), _chunked(p, chunk), p, n,
                                                   radius, max_width))
    i = np.flatnonzero(found[: len(p)])
    j = j[: len(p)][i]
    axis = p[j] - p[i]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    # The first finger presses along +axis onto inward normal -n_i, the second along -axis
    # onto -n_j.
    inside = (np.sum(axis * -n[i], 1) >= cos_cone) & (np.sum(axis * n[j], 1) >= cos_cone)
    return idx[i[inside]], idx[j[inside]]


def _chunked(x: np.ndarray, chunk: int) -> np.ndarray:
    """``x`` (N, ...) as (ceil(N / chunk), chunk, ...), the last chunk padded with its first row."""
    pad = -len(x) % chunk
    x = np.concatenate([x, np.repeat(x[:1], pad, axis=0)]) if pad else x
    return x.reshape(-1, chunk, *x.shape[1:])


@jax.jit
def _ray_exits(rays, starts, p, n, radius, max_width):
    """Per ray (chunks (C, c, 3) of ``rays`` from ``starts``), the nearest sample j within
    ``radius`` of it, more than half a radius and at most ``max_width`` along it, whose outward
    normal faces along the ray: j and whether there is one, (C·c,) each."""

    def chunk(dq):
        d, q = dq
        rel = p[None, :, :] - q[:, None, :]  # (c, S, 3)
        t = jnp.einsum("csk,ck->cs", rel, d)  # along the ray; across it |rel|² - t²
        perp2 = jnp.sum(rel * rel, axis=-1) - t * t
        hit = (d @ n.T > 0.0) & (perp2 <= radius * radius) & (t > 0.5 * radius) & (t <= max_width)
        t = jnp.where(hit, t, jnp.inf)
        return jnp.argmin(t, axis=1), jnp.isfinite(jnp.min(t, axis=1))

    j, found = jax.lax.map(chunk, (rays, starts))
    return j.reshape(-1), found.reshape(-1)


def antipodal_candidates(
    points, normals, valid, count: int = DEFAULT_CANDIDATES, friction: float = 0.4, max_width: float = 0.12,
    part_prob: np.ndarray | None = None, seed: int = 0,
) -> CarriedGrasps:
    """``count`` grasp candidates on a scan (:class:`CarriedGrasps`; none when it has no
    antipodal pair): the antipodal pairs of :func:`antipodal_pairs`, each approached along the
    one of ``_APPROACHES`` directions about its closing axis (at a random offset) along which
    the object reaches least far back behind the contacts (:func:`_reach_behind`), where a
    gripper's palm would be.

    ``part_prob`` (N, S), optional: the samples' part labels. Each part whose samples hold both
    contacts of some pair (probability ≥ 0.5 at both) then gets an equal share of the
    candidates drawn among those pairs, and the last share is drawn among all pairs, so a small
    part (a mug's handle) has as many candidates as the body. Deterministic for a ``seed``.
    Raises InputError for non-finite samples or a count below 1."""
    points, normals = np.asarray(points, np.float32), np.asarray(normals, np.float32)
    valid = np.asarray(valid, bool)
    if count < 1 or int(count) != count:
        raise InputError(f"grasp candidate count must be a positive integer, got {count}")
    if not (np.all(np.isfinite(points[valid])) and np.all(np.isfinite(normals[valid]))):
        raise InputError("scan points and normals must be finite to sample grasp candidates on them")
    i, j = antipodal_pairs(points, normals, valid, friction, max_width, seed=seed)
    if len(i) == 0:
        return CarriedGrasps.empty(0)
    rng = np.random.default_rng(seed)
    pools = []
    if part_prob is not None:
        probs = np.asarray(part_prob, np.float32)
        pools = [np.flatnonzero((row[i] >= 0.5) & (row[j] >= 0.5)) for row in probs]
        pools = [pool for pool in pools if len(pool)]
    pools.append(np.arange(len(i)))
    shares = np.full(len(pools), count // len(pools))
    shares[-1] += count - shares.sum()
    chosen = np.concatenate([rng.choice(pool, share, replace=share > len(pool)) for pool, share in zip(pools, shares)])
    chosen = rng.permutation(chosen)  # any leading rows are a sample of all of them (TaskCapacity.grasps)
    a, b = points[i[chosen]], points[j[chosen]]
    span = np.linalg.norm(b - a, axis=1)
    axis = (b - a) / span[:, None]
    ref = np.where(np.abs(axis[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    u = ref - np.sum(ref * axis, 1, keepdims=True) * axis
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    w = np.cross(axis, u)
    # Of _APPROACHES directions about the closing axis (a random offset each), the one along
    # which the object reaches least far back behind the contacts, towards where a palm would
    # be: a pinch on a rim is approached over the rim, not through the body.
    offset = rng.uniform(0.0, 2.0 * np.pi, (len(chosen), 1))
    angles = offset + np.linspace(0.0, 2.0 * np.pi, _APPROACHES, endpoint=False)[None]
    reach = _reach_behind(points[valid], 0.5 * (a + b), axis, u, w, angles, 0.5 * span)
    angle = np.take_along_axis(angles, np.argmin(reach, axis=1)[:, None], 1)
    approach = np.cos(angle) * u + np.sin(angle) * w
    return CarriedGrasps(np.stack([a, b], 1).astype(np.float32), approach.astype(np.float32),
                         np.ones(len(chosen), bool))


def _reach_behind(points, mid, axis, u, w, angles, half_span, chunk: int = 128) -> np.ndarray:
    """(G, K) how far the samples reach back behind each grasp's contacts' midpoint (against its
    approach ``cos θ u + sin θ w``, θ = ``angles``) within the slab a gripper's fingers and
    palm cover: ``_SLAB`` either side of the closing plane, and ``_SLAB`` past either contact
    along the closing axis."""
    rows = [_chunked(np.asarray(x, np.float32), chunk) for x in (mid, axis, u, w, angles, half_span)]
    return np.asarray(_reach_kernel(jnp.asarray(points, jnp.float32), *rows))[: len(mid)]


@jax.jit
def _reach_kernel(points, mid, axis, u, w, angles, half_span):
    def chunk(row):
        m, ax, uu, ww, ang, half = row
        rel = points[None, :, :] - m[:, None, :]  # (c, S, 3)
        lx = jnp.einsum("csk,ck->cs", rel, ax)
        ru = jnp.einsum("csk,ck->cs", rel, uu)
        rw = jnp.einsum("csk,ck->cs", rel, ww)
        across = jnp.abs(lx) <= half[:, None] + _SLAB
        c, sn = jnp.cos(ang)[:, :, None], jnp.sin(ang)[:, :, None]  # (c, K, 1)
        along = c * ru[:, None] + sn * rw[:, None]  # along the approach
        side = jnp.abs(c * rw[:, None] - sn * ru[:, None])  # across it, in the closing plane's normal
        return jnp.max(jnp.where(across[:, None] & (side <= _SLAB), -along, 0.0), axis=-1)

    return jax.lax.map(chunk, (mid, axis, u, w, angles, half_span)).reshape(-1, angles.shape[-1])


def posed_grasps(
    grasps: CarriedGrasps, pose: Float[Array, "4 4"], scale: Float[Array, "3"] | None, ok: Bool[Array, ""],
    config,
) -> tuple[GraspSample, Bool[Array, "G"]]:
    """The candidates moved by a registration (scan → camera: stretched by ``scale`` along the
    scan's axes, then ``pose``), as gripper poses for ``config.gripper`` (a
    :class:`~vimex_jax.grasp.GraspConfig`): x along the posed contacts, z the posed approach
    made perpendicular to it, the contacts' midpoint near the fingertips; opening the posed contact width plus ``config.clearance``, up to the gripper's. Returns the
    samples (``contact`` the first contact) and which are real (``ok`` False: none)."""
    rot, trans = pose[:3, :3], pose[:3, 3]
    s = jnp.ones(3) if scale is None else scale
    c = jnp.einsum("ij,gkj->gki", rot, grasps.contacts * s) + trans
    axis = c[:, 1] - c[:, 0]
    span = jnp.linalg.norm(axis, axis=1)
    axis = axis / jnp.maximum(span, 1e-9)[:, None]
    z = jnp.einsum("ij,gj->gi", rot, grasps.approach * s)
    z = z - jnp.sum(z * axis, 1, keepdims=True) * axis
    z = z / jnp.maximum(jnp.linalg.norm(z, axis=1, keepdims=True), 1e-9)
    grip = config.gripper
    along = grip.tip_extent - _TIP_SHARE * grip.finger_length  # the midpoint's gripper-frame z
    origin = 0.5 * (c[:, 0] + c[:, 1]) - along * z
    pose_g = jax.vmap(frame_pose)(axis, z, origin)
    width = jnp.minimum(span + config.clearance, grip.max_opening)
    real = grasps.valid & ok & (span + _MIN_CLEARANCE_SHARE * config.clearance <= grip.max_opening)
    return GraspSample(pose_g, width, c[:, 0]), real


def carried_geometry(context: GraspContext, particle: GraspSample) -> Float[Array, ""]:
    """0 for a posed candidate the gripper can take, ``-inf`` otherwise: at the grasp and coming
    in along its approach from a finger's length back, no gripper point within
    ``collision_radius`` of a valid scene point (the caller includes the object's own seen
    points: the scan stands for the object, but a fit is not exact) and every one
    ``support_clearance`` above the support plane. The field's voxels are not read:
    the posed scan is the object's solid (a grasp it passes through is refused where the scan's
    contacts are weighed), and the scan's terms rank the candidates that pass."""
    cfg = context.config
    grip = cfg.gripper
    # The open gripper at the grasp and coming in along its approach from a finger's length
    # back: the pads slide onto the object from outside. Its lowest point on the way is a
    # corner of one of its boxes at the grasp or at the start (a box's lowest point is a
    # corner, and the height moves linearly along the approach).
    boxes = gripper_boxes(grip, particle.width)
    bits = jnp.asarray(_CORNERS)  # (8, 3)
    corners = (boxes.lo[:, None] + bits[None] * (boxes.hi - boxes.lo)[:, None]).reshape(-1, 3)
    corners = jnp.concatenate([corners, corners - jnp.array([0.0, 0.0, grip.finger_length])])
    points = transform_by_axis(particle.pose, corners.T)
    hits_scene = collides_with_points(grip, particle.pose, particle.width, context.scene.points, context.scene.valid,
                                      cfg.collision_radius, sweep=grip.finger_length)
    ok = ~hits_scene & ~below_support(context.scene, points, cfg.support_clearance)
    return jnp.where(ok, 0.0, NEG_INF)


def weigh_carried(field: ObjectField, context: GraspContext, samples: GraspSample, real: Bool[Array, "G"]):
    """:func:`carried_geometry` of every posed candidate, ``-inf`` where not ``real`` or the
    field is not valid."""
    logw = jax.vmap(carried_geometry, in_axes=(None, 0))(context, samples)
    return jnp.where(real & field.valid, logw, NEG_INF)

