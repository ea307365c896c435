"""Visible and occluded grasp particle filters on a hand-built box-on-a-table field."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import vimex_jax.grasp as grasp
from vimex_jax.errors import InputError
from vimex_jax.fields import ObjectField, complete_field, scan_parts
from vimex_jax.geometry import register
from vimex_jax.geometry.register import Registration
from vimex_jax.memory import shape_model
from vimex_jax.geometry import voxels
from vimex_jax.grasp import (
    GraspConfig,
    GraspContext,
    GraspSample,
    GripperConfig,
    SceneCollision,
    infer_grasps,
)
from vimex_jax.grasp.affordance import draw, normalize_log_weights, weigh
from vimex_jax.grasp.config import ALIGN_TEMPERATURE, CENTER_SIGMA, CONTACT_DEPTH, PART_WEIGHT
from vimex_jax.grasp.gripper import gripper_points
from vimex_jax.grasp.occluded import OCCLUDED_GRASP, distance_at, occluded_distance, weigh_occluded
from vimex_jax.grasp.visible import VISIBLE_GRASP, frame_pose, part_term, surface_sums, weigh_visible

VOXEL = 0.004
ORIGIN = np.array([-0.064, -0.064, 0.46], np.float32)
DEPTH = 0.032  # the box's extent along z: its antipodal distance through the front face
FRONT_Z = 0.502  # centre of the front (surface) voxel layer
TABLE_Y = 0.0285


def make_field(state, normals, part_prob, metadata, origin=ORIGIN, voxel=VOXEL, valid=True):
    """An ObjectField from numpy arrays; the summed-area tables integrate p over m³."""
    voxel = np.broadcast_to(np.asarray(voxel, np.float32), (3,))
    pp = jnp.asarray(part_prob, jnp.float32)
    sat = jnp.stack([voxels.summed_area_table(p * float(np.prod(voxel))) for p in pp])
    return ObjectField(
        voxels.VoxelGrid(jnp.asarray(origin, jnp.float32), jnp.asarray(voxel)),
        jnp.asarray(state, jnp.int8),
        jnp.asarray(normals, jnp.float32),
        pp,
        sat,
        jnp.asarray(metadata, jnp.float32),
        jnp.asarray(valid),
    )


def box_field(n=32):
    """A 4 x 5.6 x 3.2 cm box seen from the front (camera at the origin looking +z).

    Front face: surface voxels at z in [0.500, 0.504] with normals (0, 0, -1); behind it,
    occluded to the back face at z = 0.532. Part 0, the "handle", is the strip x < -5 mm:
    p = 0.95 on its surface, 0.05 on the rest of the face, 0.3 on occluded voxels. The
    antipodal metadata is the box depth, 3.2 cm. The table is the plane y = 2.85 cm below it.
    """
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1)
    c = ORIGIN + (idx + 0.5) * VOXEL
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    foot = (np.abs(x) < 0.02) & (np.abs(y) < 0.028)
    front = foot & (z > 0.500) & (z < 0.504)
    behind = foot & (z > 0.504) & (z < 0.532)
    state = np.where(front, voxels.SURFACE, np.where(behind, voxels.OCCLUDED, voxels.NULL))
    normals = np.zeros((n, n, n, 3), np.float32)
    normals[front] = (0.0, 0.0, -1.0)
    p = np.where(front, np.where(x < -0.005, 0.95, 0.05), np.where(behind, 0.3, 0.0))
    meta = np.zeros((n, n, n, 1), np.float32)
    meta[front, 0] = DEPTH
    return make_field(state, normals, p[None], meta)


def table_points(size=1024):
    """The visible table (1 cm lattice on y = TABLE_Y, none under the box), padded to ``size``
    rows; padding rows sit inside the object and must be ignored."""
    gx, gz = np.meshgrid(np.linspace(-0.15, 0.15, 31), np.linspace(0.40, 0.70, 31), indexing="ij")
    pts = np.stack([gx.ravel(), np.full(gx.size, TABLE_Y), gz.ravel()], 1)
    pts = pts[~((np.abs(pts[:, 0]) < 0.02) & (pts[:, 2] > 0.50) & (pts[:, 2] < 0.532))]
    out = np.tile(np.array([[0.0, 0.0, 0.51]]), (size, 1))
    out[: len(pts)] = pts
    valid = np.arange(size) < len(pts)
    return jnp.asarray(out, jnp.float32), jnp.asarray(valid)


# One compiled config per size keeps the suite fast: a 2048-particle run for the "best grasp"
# checks (1024 per routine) and a 64-particle one for the rest.
CFG_BIG = GraspConfig(num_particles=2048, visible_fraction=0.5, top_k=16)
CFG_SMALL = GraspConfig(num_particles=64, top_k=4)
_draw = jax.jit(draw, static_argnums=(0, 4))
_weigh = jax.jit(weigh, static_argnums=0)
_ONE_VIS = jax.jit(weigh_visible)


@pytest.fixture(scope="module")
def field():
    return box_field()


@pytest.fixture(scope="module")
def table():
    return table_points()


@pytest.fixture(scope="module")
def big_run(field, table):
    return infer_grasps(field, *table, 0, jax.random.key(0), CFG_BIG)


def _best_of(out, routine, k):
    lw = np.where(np.asarray(out.routine) == routine, np.asarray(out.log_weight), -np.inf)
    return np.argsort(-lw, kind="stable")[:k]


def _context(table, config=GraspConfig()):
    return GraspContext(SceneCollision(*table), jnp.int32(0), config)


def _camera_points(pose, width, config=GraspConfig()):
    pose = np.asarray(pose, np.float64)
    return np.asarray(gripper_points(config.gripper, width)) @ pose[:3, :3].T + pose[:3, 3]


def _states(field, pts):
    """Voxel states at camera-frame points, in NumPy (NULL outside the grid)."""
    state = np.asarray(field.state)
    idx = np.floor((pts - np.asarray(field.grid.origin)) / np.asarray(field.grid.voxel_size)).astype(int)
    inside = np.all((idx >= 0) & (idx < state.shape), axis=1)
    idx = np.clip(idx, 0, np.array(state.shape) - 1)
    return np.where(inside, state[idx[:, 0], idx[:, 1], idx[:, 2]], voxels.NULL)


def _hand_grasp(contact, closing, approach, offset):
    closing, approach = jnp.asarray(closing, jnp.float32), jnp.asarray(approach, jnp.float32)
    x_mid = jnp.asarray(contact, jnp.float32) + jnp.asarray(offset, jnp.float32)
    return GraspSample(frame_pose(closing, approach, x_mid), jnp.float32(DEPTH + 0.01), jnp.asarray(contact, jnp.float32))


def test_best_visible_grasp_is_antipodal_on_the_handle(field, big_run):
    out, cfg = big_run, CFG_BIG
    lw = np.asarray(out.log_weight)
    vis = np.asarray(out.routine) == grasp.VISIBLE
    assert vis.sum() == 1024 and np.isfinite(lw[vis]).sum() > 50 and not np.isnan(lw).any()
    assert np.isclose(jax.nn.logsumexp(out.log_weight), 0.0, atol=1e-5)
    top = np.asarray(out.best)
    assert np.all(np.diff(lw[top]) <= 0) and lw[top[0]] == lw.max()
    for i in _best_of(out, grasp.VISIBLE, 4):
        pose, contact = np.asarray(out.pose[i]), np.asarray(out.contact[i])
        assert contact[0] < -0.004  # on the handle strip, whose voxels end at x = -4 mm
        assert abs(contact[2] - FRONT_Z) <= 0.5 * VOXEL  # in the front surface layer
        assert abs(pose[:3, 0] @ np.array([0.0, 0.0, -1.0])) > 0.99  # closing along the normal
        # The fingertip centre is half the antipodal distance behind the contact.
        np.testing.assert_allclose(pose[:3, 3], contact + [0.0, 0.0, DEPTH / 2], atol=0.008)
        assert np.isclose(out.width[i], DEPTH + cfg.clearance)
        assert out.part[i] == 0
        assert not np.any(_states(field, _camera_points(pose, float(out.width[i]))) == voxels.SURFACE)


def test_surface_penetration_and_table_collision_are_neg_inf(field, table):
    ctx = _context(table)
    contact = [-0.012, 0.0, FRONT_Z]
    inside = [0.0, 0.0, DEPTH / 2]
    # Closing along the normal, approaching from the left (+x): fingers in front of and behind
    # the box, palm off to the side.
    good = _hand_grasp(contact, [0, 0, 1], [1, 0, 0], inside)
    assert np.isfinite(_ONE_VIS(field, ctx, good))
    # Closing parallel to the face, approaching along +z: one finger cuts through the face.
    through = _hand_grasp(contact, [1, 0, 0], [0, 0, 1], [0, 0, 0])
    pts = _camera_points(through.pose, float(through.width))
    assert np.any(_states(field, pts) == voxels.SURFACE)
    assert _ONE_VIS(field, ctx, through) == -np.inf
    # Approaching from below (-y): misses the face but the palm and fingers sink into the table.
    below = _hand_grasp(contact, [0, 0, 1], [0, -1, 0], inside)
    assert not np.any(_states(field, _camera_points(below.pose, float(below.width))) == voxels.SURFACE)
    assert _ONE_VIS(field, ctx, below) == -np.inf
    no_table = GraspContext(SceneCollision(table[0], jnp.zeros_like(table[1])), ctx.part, ctx.config)
    assert np.isfinite(_ONE_VIS(field, no_table, below))
    # The object must fit: an opening narrower than the antipodal distance is inadmissible.
    narrow = good._replace(width=jnp.float32(DEPTH - 0.002))
    assert _ONE_VIS(field, ctx, narrow) == -np.inf


def test_part_term_is_the_normalised_surface_share(field):
    """Brute force over voxel centres: mean p over the surface voxels in the cube, its log
    against the surface's largest and smallest log p, clipped to [-weight, 0]."""
    sums = surface_sums(field)
    state, prob = np.asarray(field.state), np.asarray(field.part_prob[0])
    centres = np.asarray(voxels.voxel_centers(field.grid, state.shape))
    surface = state == voxels.SURFACE
    hi, lo = np.log(prob[surface].max()), np.log(prob[surface].min())
    half = 0.01
    for center in ([-0.006, 0.001, FRONT_Z], [0.005, 0.011, FRONT_Z], [-0.025, 0.001, FRONT_Z], [0.015, 0.001, FRONT_Z]):
        center = np.asarray(center, np.float32)
        inside = np.all(np.abs(centres - center) <= half, axis=-1) & surface
        share = prob[inside].mean()
        expected = 4.0 * np.clip((np.log(share) - hi) / (hi - lo), -1.0, 0.0)
        got = part_term(field, sums, jnp.int32(0), jnp.asarray(center), half, 4.0)
        assert np.isclose(float(got), expected, atol=1e-4), (center, float(got), expected)
    # A field whose surface carries no part contrast gives no part evidence: 0, not NaN.
    flat = field._replace(part_prob=jnp.where(field.state == voxels.SURFACE, 0.5, field.part_prob))
    assert float(part_term(flat, surface_sums(flat), jnp.int32(0), jnp.asarray([0.0, 0.0, FRONT_Z]), half, 4.0)) == 0.0


def test_visible_weight_terms_hand_computed(field, table):
    cfg = GraspConfig()
    ctx = _context(table, cfg)
    contact = np.array([-0.0125, 0.001, FRONT_Z])
    offset = np.array([0.0, 0.001, DEPTH / 2 + 0.002])
    tilt = 0.2
    closing = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    approach = np.array([np.cos(tilt), 0.0, -np.sin(tilt)])
    g = _hand_grasp(contact, closing, approach, offset)
    # Part mass: the mean part probability over the surface voxels in the 2 cm cube around the
    # contact, counted by hand over voxel centres (-0.062 + 0.004 i in x and y, 0.462 + 0.004 k
    # in z): x -0.022..-0.006 of which 4 lie on the box (all on the handle strip), y
    # -0.006..0.010 (5), z 0.494..0.510 of which only the surface layer counts; every one of
    # those 20 voxels has p = 0.95 (the occluded layers' 0.3 and the empty layers do not count).
    # The part term normalises log(share) by the surface spread, log 0.95 - log 0.05.
    share = 0.95
    scaled = np.clip((np.log(share) - np.log(0.95)) / (np.log(0.95) - np.log(0.05)), -1, 0)
    expected = (
        np.log(0.95)
        + PART_WEIGHT * scaled
        + (np.cos(tilt) - 1) / ALIGN_TEMPERATURE
        - np.sum((contact + [0, 0, DEPTH / 2] - (contact + offset)) ** 2) / (2 * CENTER_SIGMA**2)
    )
    assert np.isclose(_ONE_VIS(field, ctx, g), expected, rtol=1e-4)


def test_best_occluded_grasp_lies_in_empty_space(field, table, big_run):
    out, cfg = big_run, CFG_BIG
    occluded = np.asarray(out.routine) == grasp.OCCLUDED
    assert occluded.sum() == 1024 and np.isfinite(np.asarray(out.log_weight)[occluded]).sum() > 10
    dist = np.asarray(occluded_distance(field))
    occ_centres = np.asarray(voxels.voxel_centers(field.grid, (32, 32, 32)))[np.asarray(field.state) == voxels.OCCLUDED]
    tp, tv = (np.asarray(a) for a in table)
    for i in _best_of(out, grasp.OCCLUDED, 4):
        pose = np.asarray(out.pose[i])
        pts = _camera_points(pose, float(out.width[i]))
        assert np.all(_states(field, pts) == voxels.NULL)
        d_table = np.linalg.norm(pts[:, None] - tp[tv][None], axis=-1).min()
        assert d_table > cfg.collision_radius
        # The fingers straddle the box: the occluded body lies between the finger inner faces.
        local = (occ_centres - pose[:3, 3]) @ pose[:3, :3]
        assert np.all(np.abs(local[:, 0]) < 0.5 * float(out.width[i]))
        d_occ = np.linalg.norm(pts[:, None] - occ_centres[None], axis=-1).min()
        assert d_occ > 0.0
        assert np.dot(-pose[:3, 2], [0.0, 0.0, -1.0]) > 0  # approach from the seen side
    assert dist.max() < 1.0  # some occluded voxel exists, so no "far" sentinel


def test_occluded_distance_matches_brute_force():
    rng = np.random.default_rng(0)
    shape = (7, 5, 4)
    state = rng.choice([0, 1, 2], size=shape, p=[0.6, 0.2, 0.2]).astype(np.int8)
    voxel = np.array([0.004, 0.006, 0.003], np.float32)
    origin = np.array([0.01, -0.02, 0.3], np.float32)
    f = make_field(state, np.zeros((*shape, 3)), np.zeros((1, *shape)), np.zeros((*shape, 1)), origin, voxel)
    centres = np.asarray(voxels.voxel_centers(f.grid, shape))
    occ = centres[state == voxels.OCCLUDED]
    brute = np.linalg.norm(centres[..., None, :] - occ, axis=-1).min(-1)
    dist = occluded_distance(f)
    np.testing.assert_allclose(dist, brute, atol=1e-6)
    # Anywhere, in or outside the grid, the read-out is within half a voxel diagonal of the
    # truth from above (a lower bound at voxel resolution); inside the grid from both sides.
    half_diag = 0.5 * float(np.linalg.norm(voxel))
    lo, hi = origin, origin + np.asarray(shape) * voxel
    queries = lo - 0.01 + rng.uniform(0, 1, (300, 3)) * (hi - lo + 0.02)
    est = np.asarray(jax.vmap(distance_at, in_axes=(None, None, 0))(f, dist, jnp.asarray(queries, jnp.float32)))
    true = np.linalg.norm(queries[:, None] - occ[None], axis=-1).min(-1)
    assert np.all(est <= true + half_diag + 1e-6)
    inside = np.all((queries >= lo) & (queries < hi), axis=1)
    assert inside.sum() > 0 and (~inside).sum() > 50
    assert np.all(np.abs(est - true)[inside] <= half_diag + 1e-6)
    # Far outside, the estimate approaches the truth (the lower bound is tight at a distance).
    far = np.array([[0.5, 0.0, 0.3]])
    est_far = float(distance_at(f, dist, jnp.asarray(far[0], jnp.float32)))
    true_far = np.linalg.norm(far - occ, axis=-1).min()
    assert abs(est_far - true_far) < 0.05 * true_far


def test_empty_or_invalid_fields_give_all_neg_inf_without_nan(field, table):
    empty = field._replace(state=jnp.zeros_like(field.state))
    invalid = field._replace(valid=jnp.asarray(False))
    for f in (empty, invalid):
        out = infer_grasps(f, *table, 0, jax.random.key(2), CFG_SMALL)
        for leaf in jax.tree.leaves(out):
            assert not np.any(np.isnan(np.asarray(leaf, np.float64)))
        assert np.all(np.asarray(out.log_weight) == -np.inf)
        assert not bool(out.any_feasible)
        assert np.all((np.asarray(out.best) >= 0) & (np.asarray(out.best) < 64))


_ONE = {VISIBLE_GRASP: _ONE_VIS, OCCLUDED_GRASP: jax.jit(weigh_occluded)}


def _finite_first(samples, logw, k):
    order = np.argsort(-np.asarray(logw), kind="stable")[:k]
    return [jax.tree.map(lambda a, i=i: a[i], samples) for i in order]


def _drawn_and_weighed(aff, field, table):
    """CFG_SMALL's count of ``aff``'s particles (48 visible, 16 occluded: the programs the mixing
    check compiles too) and their vmapped weights, for the compiled-against-loop/eager checks."""
    ctx = _context(table, CFG_SMALL)
    n = CFG_SMALL.num_visible if aff is VISIBLE_GRASP else CFG_SMALL.num_occluded
    samples = _draw(aff, field, ctx, jax.random.key(3), n)
    return ctx, samples, np.asarray(_weigh(aff, field, ctx, samples))


@pytest.mark.parametrize("aff", [VISIBLE_GRASP, OCCLUDED_GRASP], ids=["visible", "occluded"])
def test_vmapped_weighting_equals_a_loop(field, table, aff):
    ctx, samples, batched = _drawn_and_weighed(aff, field, table)
    assert np.isfinite(batched).sum() >= 2 and np.isinf(batched).sum() >= 2
    looped = [float(_ONE[aff](field, ctx, jax.tree.map(lambda a, i=i: a[i], samples))) for i in range(len(batched))]
    np.testing.assert_allclose(batched, looped, rtol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("aff", [VISIBLE_GRASP, OCCLUDED_GRASP], ids=["visible", "occluded"])
def test_eager_weighting_equals_compiled(field, table, aff):
    """Op by op (no jit) equals compiled, on the best particle (eager costs 4-8 s per routine)."""
    ctx, samples, batched = _drawn_and_weighed(aff, field, table)
    with jax.disable_jit():
        for particle in _finite_first(samples, batched, 1):
            eager = float(aff.log_density(field, ctx, particle))
            np.testing.assert_allclose(eager, float(_ONE[aff](field, ctx, particle)), rtol=1e-5)


@pytest.mark.slow
def test_full_inference_jit_matches_eager(field, table):
    key = jax.random.key(3)
    compiled = infer_grasps(field, *table, 0, key, CFG_SMALL)
    with jax.disable_jit():
        eager = infer_grasps(field, *table, 0, key, CFG_SMALL)
    np.testing.assert_allclose(eager.pose, compiled.pose, atol=1e-5)
    np.testing.assert_allclose(eager.width, compiled.width, atol=1e-6)
    finite = np.isfinite(np.asarray(compiled.log_weight))
    np.testing.assert_array_equal(np.isfinite(np.asarray(eager.log_weight)), finite)
    np.testing.assert_allclose(np.asarray(eager.log_weight)[finite], np.asarray(compiled.log_weight)[finite], atol=1e-3)


def test_mixing_normalises_the_union(field, table):
    key = jax.random.key(5)
    out = infer_grasps(field, *table, 0, key, CFG_SMALL)
    ctx = _context(table, CFG_SMALL)
    k_vis, k_occ = jax.random.split(key)
    n_vis, n_occ = CFG_SMALL.num_visible, CFG_SMALL.num_occluded
    assert (n_vis, n_occ) == (48, 16)  # the default visible_fraction, 0.75
    vis = _draw(VISIBLE_GRASP, field, ctx, k_vis, n_vis)
    occ = _draw(OCCLUDED_GRASP, field, ctx, k_occ, n_occ)
    np.testing.assert_allclose(out.pose, np.concatenate([vis.pose, occ.pose]), atol=1e-6)
    raw = jnp.concatenate([_weigh(VISIBLE_GRASP, field, ctx, vis), _weigh(OCCLUDED_GRASP, field, ctx, occ)])
    assert np.isfinite(np.asarray(raw)).sum() > 0
    expected = np.asarray(raw) - float(jax.nn.logsumexp(raw))
    np.testing.assert_allclose(out.log_weight, expected, atol=1e-4)
    np.testing.assert_array_equal(out.routine, [grasp.VISIBLE] * n_vis + [grasp.OCCLUDED] * n_occ)
    np.testing.assert_array_equal(out.best, np.argsort(-expected, kind="stable")[:4])


def test_normalisation_is_safe():
    out = normalize_log_weights(jnp.array([-jnp.inf, -jnp.inf]))
    assert np.all(np.asarray(out) == -np.inf)
    out = normalize_log_weights(jnp.array([0.0, jnp.nan, np.log(3.0), -jnp.inf]))
    np.testing.assert_allclose(np.exp(out), [0.25, 0.0, 0.75, 0.0], atol=1e-6)


def test_new_scene_of_the_same_shape_does_not_recompile(field, table):
    infer_grasps(field, *table, 0, jax.random.key(6), CFG_SMALL)
    before = grasp._infer_grasps._cache_size()
    moved = field._replace(grid=field.grid._replace(origin=field.grid.origin + 0.01))
    infer_grasps(moved, table[0] + 0.01, table[1], 0, jax.random.key(7), CFG_SMALL)
    retuned = GraspConfig(
        num_particles=64, top_k=4, cone_margin=0.05, friction=0.3, gripper=GripperConfig(max_opening=0.1),
    )
    infer_grasps(field, *table, 0, jax.random.key(8), retuned)
    assert grasp._infer_grasps._cache_size() == before


def test_bad_inputs_raise_input_errors(field, table):
    key = jax.random.key(0)
    with pytest.raises(InputError, match="scene_points"):
        infer_grasps(field, table[0][:, :2], table[1], 0, key)
    with pytest.raises(InputError, match="scene_valid"):
        infer_grasps(field, *table[:1], table[1][:10], 0, key)
    with pytest.raises(InputError, match="part"):
        infer_grasps(field, *table, 3, key)
    with pytest.raises(InputError, match="normals"):
        infer_grasps(field._replace(normals=field.normals[..., :2]), *table, 0, key)
    with pytest.raises(InputError, match="top_k"):
        GraspConfig(num_particles=8, top_k=9)
    with pytest.raises(InputError, match="visible_fraction"):
        GraspConfig(visible_fraction=1.5)
    # A bad number is named by its path, and the gripper slot must hold a GripperConfig.
    with pytest.raises(InputError, match=r"GraspConfig\.cone_margin must be >= 0, got -0\.1"):
        GraspConfig(cone_margin=-0.1)
    with pytest.raises(InputError, match=r"GraspConfig\.insert_depth must be >= 0, got nan"):
        GraspConfig(insert_depth=float("nan"))
    with pytest.raises(InputError, match=r"GraspConfig\.gripper must be a GripperConfig, got float"):
        GraspConfig(gripper=0.5)


def _with_hidden_plate(field):
    """The box field with hidden voxels right behind the back face (z 0.532-0.56), where a grasp
    closing through the front face puts its far finger: one view cannot tell it from the box."""
    c = np.asarray(voxels.voxel_centers(field.grid, field.state.shape))
    plate = (np.abs(c[..., 0]) < 0.02) & (np.abs(c[..., 1]) < 0.028) & (c[..., 2] > 0.532) & (c[..., 2] < 0.56)
    state = np.where(plate, voxels.OCCLUDED, np.asarray(field.state))
    prob = np.where(plate[None], 0.3, np.asarray(field.part_prob))
    return make_field(state, field.normals, prob, field.metadata), c, plate


def _box_scan():
    """The box's own surface (the scan a task would hold), already in the camera frame."""
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.056, DEPTH)
    box.translate((-0.02, -0.028, 0.500))
    return jax.tree.map(jnp.asarray, shape_model(box, 3000))


_FIT = Registration(jnp.eye(4), jnp.float32(1.0), jnp.float32(0.0), jnp.bool_(True), jnp.ones(3))


@pytest.mark.slow
def test_complete_field_empties_hidden_voxels_outside_the_scan(field):
    plated, c, plate = _with_hidden_plate(field)
    done = complete_field(plated, _box_scan(), _FIT)
    state = np.asarray(done.state)
    box_hidden = np.asarray(field.state) == voxels.OCCLUDED
    assert bool(done.completed) and box_hidden.sum() > 100
    assert np.all(state[box_hidden] == voxels.OCCLUDED)  # the box's own inside stays solid
    assert np.all(state[plate] == voxels.NULL) and np.all(np.asarray(done.part_prob)[0][plate] == 0.0)
    np.testing.assert_array_equal(state[~plate], np.asarray(field.state)[~plate])
    np.testing.assert_allclose(np.asarray(done.part_sat)[0, -1, -1, -1],
                               np.asarray(done.part_prob)[0].sum() * VOXEL**3, rtol=1e-5)
    refused = complete_field(plated, _box_scan(), _FIT._replace(ok=jnp.bool_(False)))
    assert not bool(refused.completed)
    np.testing.assert_array_equal(refused.state, plated.state)


@pytest.mark.slow
def test_a_stretched_fit_completes_the_field_as_the_object_itself_would(field):
    """A scan of half the box's depth, centred on its own origin, registered stretched ×2 in
    depth: the field is completed as with the box's own scan."""
    import open3d as o3d

    plated, _, plate = _with_hidden_plate(field)
    half = o3d.geometry.TriangleMesh.create_box(0.04, 0.056, DEPTH / 2).translate((-0.02, -0.028, -DEPTH / 4))
    pose = jnp.eye(4).at[2, 3].set(0.500 + DEPTH / 2)
    fit = _FIT._replace(pose=pose, scale=jnp.array([1.0, 1.0, 2.0]))
    stretched = complete_field(plated, jax.tree.map(jnp.asarray, shape_model(half, 3000)), fit)
    own = complete_field(plated, _box_scan(), _FIT)
    assert np.all(np.asarray(stretched.state)[plate] == voxels.NULL)
    assert (np.asarray(stretched.state) == np.asarray(own.state)).mean() > 0.995
    unstretched = complete_field(plated, jax.tree.map(jnp.asarray, shape_model(half, 3000)), fit._replace(scale=jnp.ones(3)))
    hidden = np.asarray(field.state) == voxels.OCCLUDED
    assert (np.asarray(unstretched.state)[hidden] == voxels.NULL).mean() > 0.2  # half the box would be emptied


def _scan_reading_reference(field, points, prob, seen, radius, weight):
    """scan_parts in NumPy: samples binned to voxels, each voxel reads the samples of the voxels
    whose centres lie within ``radius`` of its own, and multiplies that mean into its parts."""
    outcomes = np.concatenate([prob, 1 - prob.sum(1, keepdims=True)], 1)
    p_scan, near = _scan_rows_reference(field, points, outcomes, seen, radius)
    pf = np.moveaxis(np.asarray(field.part_prob, np.float64), 0, -1)
    pf = np.concatenate([pf, 1 - pf.sum(-1, keepdims=True)], -1)
    fused = pf * p_scan ** weight
    fused = fused / fused.sum(-1, keepdims=True).clip(1e-30)
    use = (near > 0.5) & (np.asarray(field.state) != voxels.NULL)
    return np.moveaxis(np.where(use[..., None], fused, pf)[..., :-1], -1, 0), use


def _shifted(a, offset):
    """``out[i] = a[i + offset]`` (zero past the edges) over the first three axes."""
    out = np.zeros_like(a)
    src = tuple(slice(max(o, 0), a.shape[k] + min(o, 0)) for k, o in enumerate(offset))
    dst = tuple(slice(max(-o, 0), a.shape[k] + min(-o, 0)) for k, o in enumerate(offset))
    out[dst] = a[src]
    return out


def test_a_fitted_scan_multiplies_its_parts_into_the_field(field):
    """The box's scan says part 0 is the strip x < -5 mm (0.9) and not the rest (0.1); a
    padded second part stays 0; the samples at y > 2 cm were seen by no photo."""
    two = make_field(field.state, field.normals, np.stack([np.asarray(field.part_prob)[0], np.zeros(field.state.shape)]),
                     field.metadata)
    scan = _box_scan()
    pts = np.asarray(scan.points)
    prob = np.stack([np.where(pts[:, 0] < -0.005, 0.9, 0.1), np.zeros(len(pts))], 1).astype(np.float32)
    seen = pts[:, 1] < 0.02
    out = scan_parts(two, scan, jnp.asarray(prob), jnp.asarray(seen), _FIT, radius=0.005, weight=1.0)
    want, reads = _scan_reading_reference(two, pts, prob, seen, 0.005, 1.0)
    got = np.asarray(out.part_prob)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.all(got[1] == 0.0)  # the padded part
    np.testing.assert_allclose(np.asarray(out.part_sat)[0, -1, -1, -1], got[0].sum() * VOXEL**3, rtol=1e-5)
    # Where it reads the scan: the hidden side too, and not the unseen band or empty space.
    state = np.asarray(field.state)
    c = np.asarray(voxels.voxel_centers(field.grid, state.shape))
    hidden = state == voxels.OCCLUDED
    back = hidden & (c[..., 2] > 0.528) & (c[..., 1] < 0.012)
    assert back.sum() > 50 and reads[back].all()
    strip = c[..., 0] < -0.008
    assert np.all(got[0][back & strip] > 0.3 + 0.1) and np.all(got[0][back & ~strip & (c[..., 0] > -0.002)] < 0.3 - 0.1)
    band = c[..., 1] > 0.026
    assert not reads[band].any()
    np.testing.assert_array_equal(got[0][~reads], np.asarray(two.part_prob)[0][~reads])
    # A failed fit, and weight 0, leave the field's parts as they were.
    refused = scan_parts(two, scan, jnp.asarray(prob), jnp.asarray(seen), _FIT._replace(ok=jnp.bool_(False)))
    np.testing.assert_array_equal(refused.part_prob, two.part_prob)
    ignored = scan_parts(two, scan, jnp.asarray(prob), jnp.asarray(seen), _FIT, weight=0.0)
    np.testing.assert_allclose(ignored.part_prob, two.part_prob, atol=1e-6)
    # The reading follows the fit's placement: the scan moved 2 cm along x labels other voxels.
    moved = scan_parts(two, scan, jnp.asarray(prob), jnp.asarray(seen), _FIT._replace(pose=jnp.eye(4).at[0, 3].set(0.02)))
    shifted, _ = _scan_reading_reference(two, pts + [0.02, 0, 0], prob, seen, 0.005, 1.0)
    np.testing.assert_allclose(np.asarray(moved.part_prob), shifted, atol=1e-5)


def _scan_rows_reference(field, points, rows, counted, radius):
    """Each voxel's mean of ``rows`` over the ``counted`` samples binned to the voxels whose
    centres lie within ``radius`` of its own, and how many those are (NumPy)."""
    shape = np.array(field.state.shape)
    size = np.asarray(field.grid.voxel_size)
    idx = np.floor((points - np.asarray(field.grid.origin)) / size).astype(int)
    keep = counted & np.all((idx >= 0) & (idx < shape), axis=1)
    total, count = np.zeros((*shape, rows.shape[1])), np.zeros(shape)
    np.add.at(total, tuple(idx[keep].T), rows[keep])
    np.add.at(count, tuple(idx[keep].T), 1.0)
    reach = [int(np.floor(radius / h + 1e-6)) for h in size]
    near_total, near = np.zeros_like(total), np.zeros_like(count)
    for dx in range(-reach[0], reach[0] + 1):
        for dy in range(-reach[1], reach[1] + 1):
            for dz in range(-reach[2], reach[2] + 1):
                near_total += _shifted(total, (dx, dy, dz))
                near += _shifted(count, (dx, dy, dz))
    return near_total / np.maximum(near, 1e-12)[..., None], near


def test_completed_field_keeps_the_far_finger_out_of_the_hidden_side(field, table):
    plated, _, _ = _with_hidden_plate(field)
    ctx = _context(table)
    g = _hand_grasp([-0.012, 0.0, FRONT_Z], [0, 0, 1], [1, 0, 0], [0.0, 0.0, DEPTH / 2])
    # One view: the far finger may enter hidden voxels, whatever they hide.
    assert np.isfinite(_ONE_VIS(plated, ctx, g))
    # Known to be solid: it may not.
    assert _ONE_VIS(plated._replace(completed=jnp.bool_(True)), ctx, g) == -np.inf
    # The scan says the plate is empty space: admissible again, with the same weight as before.
    done = complete_field(plated, _box_scan(), _FIT)
    assert np.isclose(_ONE_VIS(done, ctx, g), _ONE_VIS(plated, ctx, g))


def _wedge_scan(tilt_deg):
    """The box with its hidden back face tilted by ``tilt_deg`` about y (camera frame): the
    front face, all the camera sees, is the box's; the far finger meets the slope."""
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.056, DEPTH)
    box.translate((-0.02, -0.028, 0.500))
    v = np.asarray(box.vertices)
    back = v[:, 2] > 0.52
    v[back, 2] = 0.532 + np.tan(np.radians(tilt_deg)) * (v[back, 0] + 0.02)
    box.vertices = o3d.utility.Vector3dVector(v)
    m = jax.tree.map(jnp.asarray, shape_model(box, 4096))
    return grasp.posed_surface(m.points, m.normals, m.valid, jnp.eye(4), jnp.bool_(True))


def test_a_registered_scan_keeps_both_contacts_in_their_friction_cones(field, table, big_run):
    from vimex_jax.grasp.contacts import pad_contacts

    wedge = _wedge_scan(40.0)
    limit = 1 / np.sqrt(1 + CFG_BIG.friction**2)

    def best_cos(out):
        b = int(out.best[0])
        _, cos = pad_contacts(wedge, out.pose[b], out.width[b], CFG_BIG.gripper, CONTACT_DEPTH)
        return np.asarray(cos)

    # One view: the best grasp closes through the front face, and its far finger meets the
    # 40° slope it cannot see, outside the cone.
    assert best_cos(big_run).min() < limit - 0.1
    # With the scan, the best grasp's two contacts both hold.
    out = infer_grasps(field, *table, 0, jax.random.key(0), CFG_BIG, surface=wedge)
    assert np.isfinite(np.asarray(out.log_weight)[int(out.best[0])])
    assert best_cos(out).min() >= limit - 0.02
    # The box's own scan changes nothing about a grasp through the front face: its far side is
    # parallel, so the term is 0 and the weights stay what one view gives.
    box = _box_scan()
    flat = grasp.posed_surface(box.points, box.normals, box.valid, jnp.eye(4), jnp.bool_(True))
    g = _hand_grasp([-0.012, 0.0, FRONT_Z], [0, 0, 1], [1, 0, 0], [0.0, 0.0, DEPTH / 2])
    term = grasp.scan_contact_term(flat, g.pose[None], g.width[None], CFG_BIG)
    np.testing.assert_allclose(np.asarray(term), 0.0, atol=1e-6)


def test_the_grasp_modules_import_one_way():
    """No import circle among ``vimex_jax.grasp.*``: the config and the shared terms sit below
    the routines, which sit below the package."""
    import ast
    import pathlib

    root = pathlib.Path(grasp.__file__).parent
    graph = {}
    for path in root.glob("*.py"):
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vimex_jax.grasp"):
                deps.add(node.module.split(".")[2] if node.module.count(".") >= 2 else "__init__")
        graph[path.stem] = deps - {path.stem}
    assert {"config", "terms", "contacts", "visible", "occluded", "particles"} <= set(graph)
    done, stack = set(), []

    def visit(name):
        assert name not in stack, f"import circle: {' -> '.join(stack + [name])}"
        if name not in done:
            stack.append(name)
            for dep in graph.get(name, ()):
                visit(dep)
            stack.pop()
            done.add(name)

    for name in graph:
        visit(name)
    assert graph["config"] <= {"gripper"} and graph["terms"] <= {"config"}


def test_openings_follow_the_contact_width_and_never_exceed_the_gripper(field, table, big_run):
    """The planned opening is the contact width plus the clearance: on the 4 × 5.6 cm box most
    feasible particles of both routines open less than the 8 cm the gripper could. A gripper
    that opens only 4.5 cm (the same shapes: no recompilation) plans no wider grasp, and still
    finds the ones across the box's 4 cm side."""
    out = big_run
    ok = np.isfinite(np.asarray(out.log_weight))
    width = np.asarray(out.width)
    routine = np.asarray(out.routine)
    for r in (0, 1):
        mine = ok & (routine == r)
        assert mine.sum() >= 10
        assert np.all(width[mine] <= 0.08 + 1e-6)
        assert np.median(width[mine]) < 0.079
    narrow = dataclasses.replace(CFG_BIG, gripper=GripperConfig(max_opening=0.045))
    small = infer_grasps(field, *table, 0, jax.random.key(0), narrow)
    ok = np.isfinite(np.asarray(small.log_weight))
    assert ok.sum() >= 10
    assert np.all(np.asarray(small.width)[ok] <= 0.045 + 1e-6)
