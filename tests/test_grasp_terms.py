"""The newer grasp terms against hand-computed answers: occupancy normals and the occluded
grasp's contact cosines, the visible far-contact tilt, the support plane, the metadata softmax
scale β and the engine's support-plane fit."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_fields import CFG as FIELD_CFG
from test_fields import INTR as FIELD_INTR
from test_fields import reference as field_reference
from test_fields import scene as field_scene
from test_grasp import (  # noqa: F401  (field and table are the box fixtures, shared)
    CFG_SMALL,
    DEPTH,
    FRONT_Z,
    TABLE_Y,
    _camera_points,
    _draw,
    _hand_grasp,
    _states,
    _wedge_scan,
    _weigh,
    box_field,
    field,
    make_field,
    table,
)
from vimex_jax import engine, fields
from vimex_jax.engine.stages import support_plane
from vimex_jax.errors import InputError
from vimex_jax.geometry import camera, voxels
from vimex_jax.grasp import (
    OCCLUDED_GRASP,
    VISIBLE_GRASP,
    GraspConfig,
    GraspContext,
    GraspSample,
    SceneCollision,
    infer_grasps,
)
from vimex_jax.grasp.config import ALIGN_TEMPERATURE, CENTER_SIGMA, DISTANCE_CAP, DISTANCE_TEMPERATURE, PART_WEIGHT
from vimex_jax.grasp.gripper import gripper_points_by_axis, transform_by_axis
from vimex_jax.grasp.occluded import (
    _min_distance,
    contact_cosines,
    occluded_distance,
    occupancy_normals,
    planned_opening,
    weigh_occluded,
)
from vimex_jax.grasp.affordance import flat_voxel_index
from vimex_jax.grasp.visible import frame_pose, weigh_visible

# The box of test_grasp.box_field in voxel indices (4 mm voxels, centres -0.062 + 0.004 i in x
# and y, 0.462 + 0.004 k in z): x 11..20, y 9..22, z 10 (the seen front layer) ..17.
BOX_LO, BOX_HI = np.array([11, 9, 10]), np.array([20, 22, 17])
BOX_CENTRE = np.array([0.0, 0.0, 0.518])  # mid-depth of the box, on a voxel boundary in x, y
EMPTY_SCENE = (jnp.zeros((8, 3), jnp.float32), jnp.zeros((8,), bool))
SAMPLES = 24  # occluded.py's _CLOSING_SAMPLES: 3.5 mm steps over the 8 cm opening

_vis = jax.jit(weigh_visible)
_occ = jax.jit(weigh_occluded)
_cosines = jax.jit(contact_cosines, static_argnums=4)


def _context(scene, config=GraspConfig(), support=None):
    return GraspContext(SceneCollision(*scene, support), jnp.int32(0), config)


def _straddle(angle, origin=BOX_CENTRE):
    """An occluded grasp approaching along +z (from the camera, into the box) with the closing
    axis turned ``angle`` about the approach from +x; contact: the front face's middle."""
    closing = jnp.asarray([np.cos(angle), np.sin(angle), 0.0], jnp.float32)
    pose = frame_pose(closing, jnp.asarray([0.0, 0.0, 1.0]), jnp.asarray(origin, jnp.float32))
    return GraspSample(pose, jnp.float32(0.08), jnp.asarray([0.001, 0.001, FRONT_Z], jnp.float32))


# --------------------------------------------------------------------------- occupancy normals


def test_occupancy_normals_are_the_box_faces_outward_axes(field):
    nrm = np.asarray(occupancy_normals(field))
    occupied = np.asarray(field.state) != voxels.NULL
    # Away from edges (two voxels: one for the [1, 2, 1] blur, one for the central difference)
    # the smoothed occupancy varies only across the face, on the face's outer layer and the
    # empty layer just outside it.
    mid = (BOX_LO + BOX_HI) // 2
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        for side, layer in ((-1, BOX_LO[axis]), (1, BOX_HI[axis])):
            expected = np.zeros(3)
            expected[axis] = side
            for depth in (0, 1):  # the face layer and the empty one outside
                idx = np.array(mid)
                idx[axis] = layer + side * depth
                assert occupied[tuple(idx)] == (depth == 0)
                for o in others:
                    for shift in (-2, 0, 2):
                        j = idx.copy()
                        j[o] = np.clip(mid[o] + shift * (BOX_HI[o] - BOX_LO[o]) // 6, BOX_LO[o] + 2, BOX_HI[o] - 2)
                        n = nrm[tuple(j)]
                        angle = np.degrees(np.arccos(np.clip(n @ expected, -1, 1)))
                        assert angle < 2.0, (axis, side, depth, j, n)
    norm = np.linalg.norm(nrm, axis=-1)
    # Zero where the blurred occupancy is flat: 3+ voxels from the box (Chebyshev) outside,
    # and 3+ voxels inside it; unit length wherever it is not zero.
    idx = np.stack(np.meshgrid(*[np.arange(32)] * 3, indexing="ij"), -1)
    outside_by = np.max(np.maximum(BOX_LO - idx, idx - BOX_HI), axis=-1)  # <= 0 inside
    assert np.all(norm[outside_by >= 3] == 0.0)
    inside_by = np.min(np.minimum(idx - BOX_LO, BOX_HI - idx), axis=-1)
    assert np.all(norm[inside_by >= 2] == 0.0)
    nonzero = norm > 0
    np.testing.assert_allclose(norm[nonzero], 1.0, atol=1e-5)
    assert nonzero[(outside_by <= 2) & (outside_by >= 1)].any()


def test_occupancy_normals_of_a_tilted_half_space_on_anisotropic_voxels():
    """Occupied where n · x < 0, n at 45° in x-y, voxels twice as long in x as in y: the
    normals must be metric (the gradient divided by each axis's voxel size), not 27° off as
    index-space gradients would be (atan(2 mm / 4 mm))."""
    shape = (20, 40, 6)
    voxel = np.array([0.004, 0.002, 0.004], np.float32)
    origin = -0.5 * np.asarray(shape) * voxel
    c = np.asarray(voxels.voxel_centers(voxels.VoxelGrid(jnp.asarray(origin), jnp.asarray(voxel)), shape))
    n_true = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0)
    height = c @ n_true
    state = np.where(height < 0, voxels.OCCLUDED, voxels.NULL)
    f = make_field(state, np.zeros((*shape, 3)), np.zeros((1, *shape)), np.zeros((*shape, 1)), origin, voxel)
    nrm = np.asarray(occupancy_normals(f))
    near = (np.abs(height) < 0.004) & (np.abs(c[..., 0]) < 0.02) & (np.abs(c[..., 1]) < 0.02)
    cos = nrm[near] @ n_true
    assert near.sum() > 20
    # A 45° staircase of 4 x 2 mm steps: each normal within 10°, their mean within 2°.
    assert np.all(cos > np.cos(np.radians(10.0))), cos.min()
    mean = nrm[near].mean(0)
    assert np.degrees(np.arccos(mean @ n_true / np.linalg.norm(mean))) < 2.0


# --------------------------------------------------------------------------- contact cosines


@pytest.mark.parametrize("degrees", [0.0, 30.0, 45.0])
def test_contact_cosines_are_the_angle_to_the_face_normal(field, degrees):
    """Closing through the box's centre in the x-y plane at ``degrees`` from its x faces: both
    fingers meet an x face (at 45° the line leaves the 4 cm x extent before the 5.6 cm y one), so
    each cosine is cos(angle). The line's 3.5 mm samples (under one 4 mm voxel) put each contact
    in the face's outer voxel layer, at |y| <= 2 cm, 2+ voxels from the y faces where the
    normals are exact (the test above); 0.01 (0.8° at 45°) covers float error and a contact one
    layer deeper."""
    a = np.radians(degrees)
    cos, holds = _cosines(field, occupancy_normals(field), _straddle(a).pose, jnp.float32(0.08), SAMPLES)
    assert bool(holds)
    np.testing.assert_allclose(cos, [np.cos(a), np.cos(a)], atol=0.01)


def test_occluded_weight_carries_the_contact_cosines_and_needs_something_to_hold(field):
    """With the same fingertip centre, the occluded weight differs between closing angles by
    the clearance terms' difference and Σ(cos - 1) / ALIGN_TEMPERATURE; a closing line that
    misses the box (moved 3.5 cm in -y, all gripper points still in empty voxels) holds nothing
    and is -inf."""
    cfg = GraspConfig()
    ctx = _context(EMPTY_SCENE, cfg)
    normals = occupancy_normals(field)

    def clearance(g):
        points = transform_by_axis(g.pose, gripper_points_by_axis(cfg.gripper, g.width))
        d = float(_min_distance(field, occluded_distance(field), points, flat_voxel_index(field, points)[0]))
        return (min(d, DISTANCE_CAP) - DISTANCE_CAP) / DISTANCE_TEMPERATURE

    square = float(_occ(field, ctx, _straddle(0.0))) - clearance(_straddle(0.0))
    assert np.isfinite(square)
    for degrees in (30.0, 45.0):
        a = np.radians(degrees)
        turned = _straddle(a)
        cos, _ = _cosines(field, normals, turned.pose, turned.width, SAMPLES)
        got = float(_occ(field, ctx, turned)) - clearance(turned) - square
        np.testing.assert_allclose(got, float(jnp.sum(cos) - 2.0) / ALIGN_TEMPERATURE, rtol=1e-4)
        np.testing.assert_allclose(got, 2.0 * (np.cos(a) - 1.0) / ALIGN_TEMPERATURE, atol=0.02 / ALIGN_TEMPERATURE)
    missing = _straddle(0.0, BOX_CENTRE + [0.0, -0.035, 0.0])
    _, holds = _cosines(field, normals, missing.pose, missing.width, SAMPLES)
    assert not bool(holds)
    pts = _camera_points(missing.pose, 0.08)
    assert np.all(_states(field, pts) == voxels.NULL)
    assert float(_occ(field, ctx, missing)) == -np.inf


@pytest.mark.parametrize("axis, extent", [(0, 0.040), (1, 0.056)])
def test_occluded_opening_is_the_occupied_span_plus_clearance_centred_on_it(field, axis, extent):
    """The box is 4 cm across x and 5.6 cm across y (voxel faces). A fingertip centre 1 cm off
    the box's middle along the closing axis moves back onto it, and the opening is the span the
    closing line crosses (within one 3.5 mm sample each side) plus the clearance, never more
    than the gripper opens; a line that misses the box keeps the centre and the full opening."""
    cfg = GraspConfig(clearance=0.01)
    closing = jnp.asarray(np.eye(3)[axis], jnp.float32)
    off = BOX_CENTRE + 0.01 * np.eye(3)[axis]
    centre, width = jax.jit(planned_opening, static_argnums=3)(field, jnp.asarray(off, jnp.float32), closing, cfg)
    step = 0.08 / (SAMPLES - 1)
    np.testing.assert_allclose(np.asarray(centre)[axis], BOX_CENTRE[axis], atol=step)
    np.testing.assert_allclose(np.delete(np.asarray(centre), axis), np.delete(off, axis), atol=1e-6)
    assert extent + cfg.clearance - step <= float(width) <= min(extent + cfg.clearance + 2 * step, 0.08)
    miss = jnp.asarray(BOX_CENTRE + [0.0, -0.035, 0.0], jnp.float32)
    centre, width = planned_opening(field, miss, jnp.asarray([1.0, 0.0, 0.0]), cfg)
    np.testing.assert_allclose(centre, miss)
    assert float(width) == pytest.approx(0.08)
    _, wide = planned_opening(field, jnp.asarray(BOX_CENTRE, jnp.float32), jnp.asarray([0.0, 1.0, 0.0]),
                              GraspConfig(clearance=0.05))
    assert float(wide) == pytest.approx(0.08)  # 5.6 cm + 5 cm, capped at the opening


# --------------------------------------------------------------------------- far tilt


def _with_r(field, r_of_centre, normals=None):
    """``field`` with R = r_of_centre(voxel centres) on its SURFACE voxels and 7 cm on the
    occluded ones (which must be ignored)."""
    state = np.asarray(field.state)
    c = np.asarray(voxels.voxel_centers(field.grid, state.shape))
    meta = np.zeros(state.shape + (1,), np.float32)
    surface = state == voxels.SURFACE
    meta[surface, 0] = r_of_centre(c[surface])
    meta[state == voxels.OCCLUDED, 0] = 0.07
    out = field._replace(metadata=jnp.asarray(meta))
    if normals is not None:
        n = np.zeros(state.shape + (3,), np.float32)
        n[surface] = normals
        out = out._replace(normals=jnp.asarray(n))
    return out


# --------------------------------------------------------------------------- support plane

# A table tilted towards the camera, its normal pointing up (-y) and back (-z) so the camera
# (the origin) is on its positive side.
TILTED_N = np.array([0.1, -1.0, -0.3]) / np.linalg.norm([0.1, -1.0, -0.3])


def _plane_at(pose, width, gap):
    """The TILTED_N plane placed so the gripper's lowest point is ``gap`` above it."""
    lowest = float(np.min(_camera_points(pose, width) @ TILTED_N))
    offset = gap - lowest
    assert offset > 0  # the camera is above the plane
    return jnp.asarray([*TILTED_N, offset], jnp.float32)


@pytest.mark.parametrize("routine", ["visible", "occluded"])
def test_support_plane_rejects_grasps_that_dip_below_it(field, table, routine):
    cfg = GraspConfig()
    if routine == "visible":
        weigh, grasp_ = _vis, _hand_grasp([-0.012, 0.0, FRONT_Z], [0, 0, 1], [1, 0, 0], [0.0, 0.0, DEPTH / 2])
        scene = table
    else:
        weigh, grasp_ = _occ, _straddle(0.0)
        scene = EMPTY_SCENE
    free = float(weigh(field, _context(scene, cfg), grasp_))
    assert np.isfinite(free)
    width = float(grasp_.width)
    c = cfg.support_clearance
    below = float(weigh(field, _context(scene, cfg, _plane_at(grasp_.pose, width, c - 0.0005)), grasp_))
    above = float(weigh(field, _context(scene, cfg, _plane_at(grasp_.pose, width, c + 0.0005)), grasp_))
    lowered = float(weigh(field, _context(scene, cfg, _plane_at(grasp_.pose, width, 0.03)), grasp_))
    # Under the object, where no table point is seen, the plane still cuts a dipping finger.
    sunk = float(weigh(field, _context(scene, cfg, _plane_at(grasp_.pose, width, -0.01)), grasp_))
    assert below == -np.inf and sunk == -np.inf
    assert above == pytest.approx(free, abs=1e-5) and lowered == pytest.approx(free, abs=1e-5)
    # A zero normal with a positive offset is a plane nothing is below.
    nothing = float(weigh(field, _context(scene, cfg, jnp.asarray([0.0, 0.0, 0.0, 1.0])), grasp_))
    assert nothing == pytest.approx(free, abs=1e-5)


def _heights(pose, width, plane):
    pts = _camera_points(pose, width)
    return pts @ np.asarray(plane[:3], np.float64) + float(plane[3])


@pytest.mark.slow  # three compiled grasp programs; the plane's cut is tested on single grasps above
def test_infer_grasps_with_a_support_plane(field, table):
    key = jax.random.key(11)
    plain = infer_grasps(field, *table, 0, key, CFG_SMALL)
    far_below = jnp.asarray([0.0, -1.0, 0.0, TABLE_Y + 1.0])
    far = infer_grasps(field, *table, 0, key, CFG_SMALL, far_below)
    # Two compiled programs: the same draws and weights, up to float rounding of the poses.
    np.testing.assert_array_equal(np.asarray(far.log_weight), np.asarray(plain.log_weight))
    np.testing.assert_allclose(np.asarray(far.pose), np.asarray(plain.pose), atol=1e-6)
    # A plane 1.5 cm below the box's centre (y = 1.5 cm): the same draws, the ones reaching
    # below it cut, the rest renormalised by one common shift.
    plane = jnp.asarray([0.0, -1.0, 0.0, 0.015])
    cut = infer_grasps(field, *table, 0, key, CFG_SMALL, plane)
    np.testing.assert_allclose(np.asarray(cut.pose), np.asarray(plain.pose), atol=1e-6)
    before, after = np.asarray(plain.log_weight), np.asarray(cut.log_weight)
    keep, had = np.isfinite(after), np.isfinite(before)
    assert np.all(had[keep]) and keep.sum() >= 2 and (had & ~keep).sum() >= 2
    for i in range(len(after)):
        low = _heights(np.asarray(plain.pose[i]), float(plain.width[i]), plane).min()
        if had[i]:
            assert keep[i] == (low >= CFG_SMALL.support_clearance), (i, low)
    shift = after[keep] - before[keep]
    np.testing.assert_allclose(shift, shift[0], atol=1e-4)
    with pytest.raises(InputError, match="support_plane"):
        infer_grasps(field, *table, 0, key, CFG_SMALL, jnp.asarray([0.0, -1.0, 0.0]))


# --------------------------------------------------------------------------- metadata scale β


def test_metadata_scale_is_the_softmax_temperature():
    depth, mask, spatial, t, parts, mem = field_scene(seed=2)
    args = (jnp.asarray(depth), jnp.asarray(mask), FIELD_INTR, jnp.asarray(spatial), t, parts, mem, 0.3)
    metas = {}
    for beta in (1.0, 50.0):
        cfg = dataclasses.replace(FIELD_CFG, metadata_scale=beta)
        f = fields.object_field(*args, cfg)
        # softmax_i(β z_i · f) is the β = 1 reference with the records' descriptors scaled by β.
        scaled = mem._replace(descriptors=mem.descriptors * beta)
        *_, state, prob, meta, _ = field_reference(depth, mask, spatial, t, parts, scaled, 0.3, cfg)
        np.testing.assert_array_equal(f.state, state)
        np.testing.assert_allclose(f.metadata, meta, atol=2e-5)
        np.testing.assert_allclose(f.part_prob, prob, atol=1e-5)  # β only touches the metadata
        metas[beta] = np.asarray(f.metadata)
    surface = np.asarray(f.state) == voxels.SURFACE
    assert np.abs(metas[1.0] - metas[50.0])[surface].max() > 0.05
    # The sharper softmax spreads the metadata over more of the records' range.
    assert metas[50.0][surface].std() > 2 * metas[1.0][surface].std()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(InputError, match="metadata_scale"):
            fields.FieldConfig(metadata_scale=bad)
    assert engine.EngineConfig().fields.metadata_scale == 100.0


# --------------------------------------------------------------------------- engine support plane

H, W = 120, 160
PLANE_INTR = camera.intrinsics_from(fx=150.0, fy=150.0, cx=79.5, cy=59.5, width=W, height=H)
TABLE_N = np.array([0.1, -0.6, -0.8]) / np.linalg.norm([0.1, -0.6, -0.8])
TABLE_D = 0.6  # the camera's height above the table


def _plane_depth(height):
    """Depth of the plane ``TABLE_N · x + TABLE_D = height`` along every pixel's ray."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - 79.5) / 150.0, (v - 59.5) / 150.0, np.ones_like(u)], -1)
    return (height - TABLE_D) / (rays @ TABLE_N)


def test_support_plane_fit_finds_the_table_outside_the_masks():
    rng = np.random.default_rng(0)
    depth = _plane_depth(0.0) + rng.normal(0, 0.001, (H, W))
    # A box whose top (8 cm up) covers most of the view: more points than the table, so only
    # the masks keep the fit on the table.
    box = np.zeros((H, W), bool)
    box[10:110, 20:140] = True
    depth[box] = _plane_depth(0.08)[box]
    depth[5, 3] = np.nan
    depth[100, 150] = 0.0
    masks = np.zeros((3, H, W), bool)
    masks[1] = box
    assert box.mean() > 0.6
    config = engine.EngineConfig(image_size=(H, W))
    points = camera.backproject(jnp.asarray(depth, jnp.float32), PLANE_INTR)
    key = jax.random.key(0)
    plane = np.asarray(support_plane(config, points, jnp.asarray(masks), key))
    assert np.degrees(np.arccos(np.clip(plane[:3] @ TABLE_N, -1, 1))) < 1.0, plane
    assert abs(plane[3] - TABLE_D) < 0.002, plane
    # Without the masks the box top is the larger plane: 8 cm nearer the camera.
    top = np.asarray(support_plane(config, points, jnp.zeros((3, H, W), bool), key))
    assert np.degrees(np.arccos(np.clip(top[:3] @ TABLE_N, -1, 1))) < 1.0, top
    assert abs(top[3] - (TABLE_D - 0.08)) < 0.002, top


def test_support_plane_fit_without_a_plane_is_no_support():
    config = engine.EngineConfig(image_size=(H, W))
    key = jax.random.key(1)
    rng = np.random.default_rng(1)
    scattered = rng.uniform(0.3, 2.0, (H, W)).astype(np.float32)
    points = camera.backproject(jnp.asarray(scattered), PLANE_INTR)
    no_masks = jnp.zeros((2, H, W), bool)
    np.testing.assert_array_equal(support_plane(config, points, no_masks, key), [0.0, 0.0, 0.0, 1.0])
    # Nothing outside the masks (an object filling the view): no table seen, so no support,
    # not a plane fitted to zero points.
    table = camera.backproject(jnp.asarray(_plane_depth(0.0), jnp.float32), PLANE_INTR)
    everything = jnp.ones((2, H, W), bool)
    np.testing.assert_array_equal(support_plane(config, table, everything, key), [0.0, 0.0, 0.0, 1.0])


# The all-parts checks below share one two-part box field, one config and one key, so each
# compiled program (the all-parts inference with and without a scan, draw and weigh of each
# routine) is built once for all of them.
ALL_PARTS_CFG = GraspConfig(num_particles=96, visible_fraction=0.5, top_k=8)
ALL_PARTS_KEY = 3


@pytest.fixture(scope="module")
def two_parts():
    """The box field with a second part whose probability is the first's complement on the
    object (a mix-up of parts would show), with its summed-area table."""
    one = box_field()
    p0 = np.asarray(one.part_prob[0])
    p1 = np.where(np.asarray(one.state) == voxels.NULL, 0.0, 1.0 - p0).astype(np.float32)
    prob = jnp.asarray(np.stack([p0, p1]))
    return one._replace(part_prob=prob, part_sat=jax.vmap(voxels.summed_area_table)(prob))


@pytest.fixture(scope="module")
def all_parts_plain(two_parts, table):
    """infer_grasps_all_parts on the two-part field without a scan."""
    from vimex_jax.grasp import infer_grasps_all_parts

    return infer_grasps_all_parts(two_parts, *table, jax.random.key(ALL_PARTS_KEY), ALL_PARTS_CFG)


def _weighed_per_routine(field, table, part, cfg=ALL_PARTS_CFG):
    """draw()'s particles of each routine for ``part`` (the all-parts key split as
    infer_grasps_all_parts splits it) and weigh()'s weights of them, concatenated."""
    k_vis, k_occ = jax.random.split(jax.random.key(ALL_PARTS_KEY))
    ctx = GraspContext(SceneCollision(*table), jnp.int32(part), cfg)
    sets = [_draw(a, field, ctx, k, n) for a, k, n in
            ((VISIBLE_GRASP, k_vis, cfg.num_visible), (OCCLUDED_GRASP, k_occ, cfg.num_occluded))]
    weights = jnp.concatenate([_weigh(a, field, ctx, s) for a, s in zip((VISIBLE_GRASP, OCCLUDED_GRASP), sets)])
    return sets, weights


def test_all_parts_weights_equal_per_part_weights_of_the_same_particles(two_parts, table, all_parts_plain):
    """infer_grasps_all_parts shares one particle set across parts: part n's weights must be
    exactly what weigh() gives those particles for part n, and the particles what draw() gives."""
    from vimex_jax.grasp.affordance import normalize_log_weights

    field, out, n_parts = two_parts, all_parts_plain, 2
    assert out.log_weight.shape == (n_parts, 96)
    for n in range(n_parts):
        (vis, occ), weights = _weighed_per_routine(field, table, n)
        np.testing.assert_allclose(out.pose[n], np.concatenate([vis.pose, occ.pose]), atol=1e-6)
        want = normalize_log_weights(weights)
        finite = np.isfinite(np.asarray(want))
        assert finite.sum() >= 3, "the fixture should admit some grasps"
        np.testing.assert_array_equal(np.isfinite(out.log_weight[n]), finite)
        np.testing.assert_allclose(np.asarray(out.log_weight[n])[finite], np.asarray(want)[finite], rtol=1e-5, atol=1e-5)
        assert int(out.part[n][0]) == n
    assert not np.allclose(np.asarray(out.log_weight[0]), np.asarray(out.log_weight[1]))


def test_cavity_width_measures_the_empty_gap_in_front_of_a_concave_side():
    """Two walls 5 cm apart (a cavity, like a mug's inside): from the inner face of one, along
    its normal, the other is ~5 cm away; from the outer face of the same wall nothing comes
    back within the reach."""
    from test_grasp import ORIGIN, VOXEL
    from vimex_jax.grasp.visible import cavity_width

    n = 40
    idx = np.arange(n)
    centre_x = ORIGIN[0] + (idx + 0.5) * VOXEL
    state = np.zeros((n, n, n), np.int8)
    # Wall A: x voxels 4-5 (surface on its +x inner face), wall B: 19-20, a 13-voxel gap.
    state[4:6] = voxels.OCCLUDED
    state[5] = voxels.SURFACE
    state[19:21] = voxels.SURFACE
    normals = np.zeros((n, n, n, 3), np.float32)
    normals[5, ..., 0] = 1.0
    field = make_field(state, normals, np.ones((1, n, n, n), np.float32) * 0.5, np.full((n, n, n, 1), 0.008))
    inner = jnp.asarray([centre_x[5], ORIGIN[1] + 20.5 * VOXEL, ORIGIN[2] + 20.5 * VOXEL], jnp.float32)
    gap = float(cavity_width(field, inner, jnp.asarray([1.0, 0.0, 0.0])))
    true_gap = centre_x[19] - VOXEL / 2 - centre_x[5]
    assert abs(gap - true_gap) <= VOXEL, (gap, true_gap)
    # The wall's outer face looks into empty space.
    assert float(cavity_width(field, inner, jnp.asarray([-1.0, 0.0, 0.0]))) == np.inf


# --------------------------------------------------------------------------- antipodal modes

P_DEEP, SHALLOW = 0.7, 0.01  # 70 % of the records say the box depth, 30 % say 1 cm


def _modes_field(field):
    """``field`` with metadata in the modes layout: the expectation over 70 % records of the box
    depth and 30 % of 1 cm (memory.antipodal_metadata rows, mixed as the field mixes them)."""
    from vimex_jax.memory import antipodal_metadata

    rows = antipodal_metadata([DEPTH, SHALLOW])
    row = P_DEEP * rows[0] + (1.0 - P_DEEP) * rows[1]
    state = np.asarray(field.state)
    meta = np.zeros(state.shape + (row.shape[0],), np.float32)
    meta[state == voxels.SURFACE] = row
    return field._replace(metadata=jnp.asarray(meta))


def test_antipodal_modes_read_back_the_records_distribution(field):
    from vimex_jax.grasp.affordance import antipodal_modes, metadata_at

    mixed = _modes_field(field)
    prob, mean = antipodal_modes(metadata_at(mixed, jnp.asarray([0.001, 0.001, FRONT_Z])))
    prob, mean = np.asarray(prob), np.asarray(mean)
    assert prob.shape == (14,) and np.isclose(prob.sum(), 1.0)
    # 1 cm falls in the [1, 2) cm mode, 3.2 cm in [3, 4.5) cm, both of records facing free space.
    np.testing.assert_allclose(prob[[1, 3]], [1.0 - P_DEEP, P_DEEP], atol=1e-6)
    np.testing.assert_allclose(mean[[1, 3]], [SHALLOW, DEPTH], rtol=1e-5)
    # Column 0 is still the plain expectation, between the two: neither mode.
    assert np.isclose(float(metadata_at(mixed, jnp.asarray([0.001, 0.001, FRONT_Z]))[0]),
                      P_DEEP * DEPTH + (1 - P_DEEP) * SHALLOW)
    # Plain [R] metadata is one mode of probability 1; an empty voxel the single mode 0.
    p1, m1 = antipodal_modes(jnp.asarray([0.05]))
    assert np.asarray(p1).tolist() == [1.0] and np.isclose(float(m1[0]), 0.05)
    p0, m0 = antipodal_modes(jnp.zeros(29))
    assert p0.shape == (14,) and np.asarray(p0)[0] == 1.0 and np.asarray(p0)[1:].sum() == 0 and float(m0[0]) == 0.0


def test_antipodal_modes_keep_the_side_the_contact_faces():
    """Records of a mug's outer wall (7.2 cm across, facing free space) and of its inner wall
    (5 mm, facing the object): a contact facing free space reads only the first, one facing
    the object only the second; a side without records falls back to every mode."""
    from vimex_jax.grasp.affordance import antipodal_modes
    from vimex_jax.memory import antipodal_metadata

    rows = antipodal_metadata([0.072, 0.005], facing=[False, True])
    row = jnp.asarray(0.5 * rows[0] + 0.5 * rows[1])
    for facing, r in ((False, 0.072), (True, 0.005)):
        prob, mean = antipodal_modes(row, jnp.asarray(facing))
        prob, mean = np.asarray(prob), np.asarray(mean)
        assert np.isclose(prob.max(), 1.0) and np.isclose(mean[prob.argmax()], r)
    both, _ = antipodal_modes(row)
    assert np.isclose(np.asarray(both).max(), 0.5)
    only_outer = jnp.asarray(rows[0])
    fallback, mean = antipodal_modes(only_outer, jnp.asarray(True))
    assert np.isclose(float(mean[np.argmax(np.asarray(fallback))]), 0.072)


def test_visible_centring_is_the_mixture_likelihood_of_the_modes(field, table):
    """A grasp centred on either mode scores log p of that mode (against 0 on a one-mode
    field); one centred on the plain expectation scores below both."""
    mixed = _modes_field(field)
    ctx = _context(table)
    contact = [-0.0099, 0.001, FRONT_Z]

    def grasp_at(r):
        g = _hand_grasp(contact, [0, 0, 1], [1, 0, 0], [0.0, 0.0, r / 2])
        return g._replace(width=jnp.float32(r + 0.01))

    deep_plain = float(_vis(field, ctx, grasp_at(DEPTH)))
    deep = float(_vis(mixed, ctx, grasp_at(DEPTH)))
    # log Σ p_k exp(-err_k² / 2σ²): the shallow mode's centre is (DEPTH - SHALLOW) / 2 away.
    sigma = CENTER_SIGMA
    other = (1 - P_DEEP) * np.exp(-(((DEPTH - SHALLOW) / 2) ** 2) / (2 * sigma**2))
    np.testing.assert_allclose(deep - deep_plain, np.log(P_DEEP + other), atol=1e-3)
    shallow = float(_vis(mixed, ctx, grasp_at(SHALLOW)))
    assert np.isfinite(shallow) and shallow < deep
    mean_r = P_DEEP * DEPTH + (1 - P_DEEP) * SHALLOW
    between = float(_vis(mixed, ctx, grasp_at(mean_r)))
    assert between < shallow - 0.2


def test_visible_sampler_draws_each_mode_by_its_probability(field, table):
    from vimex_jax.grasp.affordance import draw

    mixed = _modes_field(field)
    cfg = GraspConfig()
    samples = jax.jit(lambda k: draw(VISIBLE_GRASP, mixed, _context(table, cfg), k, 2000))(jax.random.key(3))
    width = np.asarray(samples.width)
    deep = np.isclose(width, DEPTH + cfg.clearance, atol=1e-5)
    shallow = np.isclose(width, SHALLOW + cfg.clearance, atol=1e-5)
    assert deep.sum() + shallow.sum() == 2000
    assert abs(deep.mean() - P_DEEP) < 0.04  # binomial std ≈ 0.01
    # The fingertip centre sits half the drawn mode behind the contact.
    depth_behind = np.asarray(samples.pose)[:, 2, 3] - np.asarray(samples.contact)[:, 2]
    np.testing.assert_allclose(np.median(depth_behind[deep]), DEPTH / 2, atol=2e-3)
    np.testing.assert_allclose(np.median(depth_behind[shallow]), SHALLOW / 2, atol=2e-3)


def test_visible_weight_opens_past_the_clearance_only_to_the_gripper_limit(field, table):
    """A 7.2 cm object in an 8 cm gripper: 8 mm of clearance (under the 2 cm default) is
    still a grasp; 3 mm (under a quarter of it) is not."""
    big_r = 0.072
    wide = _with_r(field, lambda c: np.full(len(c), big_r))
    ctx = _context(table)
    contact = [-0.0099, 0.001, FRONT_Z]
    g = _hand_grasp(contact, [0, 0, 1], [1, 0, 0], [0.0, 0.0, big_r / 2])
    assert np.isfinite(float(_vis(wide, ctx, g._replace(width=jnp.float32(0.08)))))
    assert float(_vis(wide, ctx, g._replace(width=jnp.float32(big_r + 0.003)))) == -np.inf


@pytest.fixture(scope="module")
def wedge():
    return _wedge_scan(40.0)


@pytest.fixture(scope="module")
def all_parts_on_wedge(two_parts, table, wedge):
    """infer_grasps_all_parts on the two-part field with the wedge's scan registered."""
    from vimex_jax.grasp import infer_grasps_all_parts

    return infer_grasps_all_parts(two_parts, *table, jax.random.key(ALL_PARTS_KEY), ALL_PARTS_CFG, surface=wedge)


def test_a_scan_adds_exactly_its_contact_term_to_both_routines(two_parts, table, wedge, all_parts_plain,
                                                               all_parts_on_wedge):
    """With a registered scan, every particle's weight is what weigh() gives it plus
    scan_contact_term, before the joint normalisation: the same particles, re-ranked."""
    from vimex_jax.grasp import infer_grasps_all_parts, scan_contact_term
    from vimex_jax.grasp.affordance import normalize_log_weights

    field, cfg, out, plain = two_parts, ALL_PARTS_CFG, all_parts_on_wedge, all_parts_plain
    np.testing.assert_allclose(out.pose, plain.pose, atol=1e-6)
    term = scan_contact_term(wedge, out.pose[0], out.width[0], cfg)
    assert np.any(np.asarray(term) < -1.0)  # the slope is outside the cone for some particles
    for n in range(2):  # the particles are shared by the parts, so is their term
        _, weights = _weighed_per_routine(field, table, n)
        want = np.asarray(normalize_log_weights(weights + term))
        finite = np.isfinite(want)
        assert finite.sum() >= 3
        np.testing.assert_array_equal(np.isfinite(out.log_weight[n]), finite)
        np.testing.assert_allclose(np.asarray(out.log_weight[n])[finite], want[finite], rtol=1e-4, atol=1e-4)
    # A refused registration (no valid sample) gives the one-view weights back.
    refused = infer_grasps_all_parts(field, *table, jax.random.key(ALL_PARTS_KEY), cfg,
                                     surface=wedge._replace(valid=jnp.zeros_like(wedge.valid)))
    np.testing.assert_allclose(np.asarray(refused.log_weight), np.asarray(plain.log_weight), rtol=1e-6, atol=1e-6)



def test_a_labelled_scan_adds_the_contacts_part_term_to_every_particle(two_parts, table, wedge, all_parts_on_wedge):
    """A scan carrying part probabilities adds scan_part_term to each particle's weight, on top
    of the friction-cone term: a grasp whose pads press on the part keeps its weight, one whose
    pads press elsewhere loses up to SCAN_PART_WEIGHT."""
    from vimex_jax.grasp import infer_grasps_all_parts, scan_contact_term, scan_part_term
    from vimex_jax.grasp.affordance import normalize_log_weights
    from vimex_jax.grasp.contacts import scan_contacts

    field, cfg, bare, key = two_parts, ALL_PARTS_CFG, all_parts_on_wedge, jax.random.key(ALL_PARTS_KEY)
    # The handle strip (x < -5 mm) is part 0 on the scan as on the field, the rest part 1.
    strip = jnp.where(wedge.points[:, 0] < -0.005, 0.9, 0.1)
    labelled = wedge._replace(part_prob=jnp.stack([strip, 1.0 - strip]))
    out = infer_grasps_all_parts(field, *table, key, cfg, surface=labelled)
    np.testing.assert_allclose(out.pose, bare.pose, atol=1e-6)
    contacts = scan_contacts(labelled, out.pose[0], out.width[0], cfg)
    cone = scan_contact_term(wedge, out.pose[0], out.width[0], cfg)
    for n in range(2):
        part = np.asarray(scan_part_term(labelled, contacts, jnp.int32(n), cfg))
        assert part.min() < -1.0 and part.max() > -1e-6  # some pads on the part, some off it
        _, weights = _weighed_per_routine(field, table, n)
        want = np.asarray(normalize_log_weights(weights + cone + part))
        finite = np.isfinite(want)
        np.testing.assert_array_equal(np.isfinite(out.log_weight[n]), finite)
        np.testing.assert_allclose(np.asarray(out.log_weight[n])[finite], want[finite], rtol=1e-4, atol=1e-4)
    # One row of probabilities per part of the field, one column per sample.
    with pytest.raises(InputError, match="part_prob must be"):
        infer_grasps_all_parts(field, *table, key, cfg, surface=wedge._replace(part_prob=jnp.ones((1, 4096))))


def test_the_occluded_part_mass_is_read_where_the_pads_press(two_parts):
    """The box's handle strip (part 0) is x < -5 mm. Closing across the box along x, the
    predicted contacts are its side faces at x = ∓2 cm, one on the handle and one on the body,
    and the part score is the mean of the part mass at the two; closing along y over the strip
    puts both pads on the handle and scores best for part 0 and worst for part 1."""
    from vimex_jax.grasp.occluded import occluded_part_score, predicted_contacts
    from vimex_jax.grasp.visible import part_term, surface_sums

    field, cfg = two_parts, GraspConfig()
    sums = surface_sums(field)
    # 6 mm behind the front face: the part cubes about the contacts reach the seen surface.
    shallow = np.array([0.0, 0.0, 0.508])
    across = _straddle(0.0, shallow)
    a, b = (np.asarray(p) for p in predicted_contacts(field, across.pose, across.width))
    np.testing.assert_allclose(a[0], -0.02, atol=0.004)
    np.testing.assert_allclose(b[0], 0.02, atol=0.004)
    np.testing.assert_allclose(a[1:], shallow[1:], atol=1e-6)
    mass = [float(part_term(field, sums, jnp.int32(0), jnp.asarray(p), cfg.part_radius, PART_WEIGHT)) for p in (a, b)]
    assert mass[0] > mass[1] + 1.0
    got = float(occluded_part_score(field, sums, jnp.int32(0), across, cfg))
    np.testing.assert_allclose(got, 0.5 * sum(mass), rtol=1e-5)
    on_strip = _straddle(np.pi / 2, shallow + [-0.013, 0.0, 0.0])
    a, b = (np.asarray(p) for p in predicted_contacts(field, on_strip.pose, on_strip.width))
    assert a[0] < -0.005 and b[0] < -0.005 and abs(a[1] - b[1]) > 0.04
    score = [float(occluded_part_score(field, sums, jnp.int32(n), on_strip, cfg)) for n in (0, 1)]
    assert score[0] > got + 0.5 and score[0] > score[1] + 1.0
    # An empty closing line reads both at the fingertip centre.
    away = _straddle(0.0, shallow + [0.0, -0.07, 0.0])
    for p in predicted_contacts(field, away.pose, away.width):
        np.testing.assert_allclose(np.asarray(p), shallow + [0.0, -0.07, 0.0], atol=1e-6)
