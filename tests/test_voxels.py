"""Voxel grids and section 5.2 voxel classification on hand-built scenes with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.geometry import camera, voxels
from vimex_jax.geometry.voxels import NULL, OCCLUDED, SURFACE

F, S = 80.0, 64  # focal length, image side; principal point at the image centre
INTR = camera.intrinsics_from(fx=F, fy=F, cx=(S - 1) / 2, cy=(S - 1) / 2, width=S, height=S)


def render(rects):
    """Depth (NaN = no hit) and hit id (-1) of front-facing rectangles (x0, x1, y0, y1, z)."""
    v, u = np.mgrid[0:S, 0:S]
    xn, yn = (u - INTR.cx) / F, (v - INTR.cy) / F
    depth = np.full((S, S), np.inf)
    ids = np.full((S, S), -1)
    for i, (x0, x1, y0, y1, z) in enumerate(rects):
        hit = (xn * z >= x0) & (xn * z <= x1) & (yn * z >= y0) & (yn * z <= y1) & (z < depth)
        depth[hit], ids[hit] = z, i
    return np.where(np.isfinite(depth), depth, np.nan).astype(np.float32), ids


def ray_hit(rects, c):
    """Analytic reference: which rectangle the ray through voxel centre ``c`` hits first, and how
    far (in pixels) its projection is from that rectangle's nearest edge."""
    best, best_z, margin = -1, np.inf, np.inf
    for i, (x0, x1, y0, y1, z) in enumerate(rects):
        x, y = c[0] * z / c[2], c[1] * z / c[2]
        d = min(x - x0, x1 - x, y - y0, y1 - y) * F / z  # > 0 inside, pixels
        margin = min(margin, abs(d))
        if d >= 0 and z < best_z:
            best, best_z = i, z
    return best, best_z, margin


def expected_states(rects, grid, shape, tol, in_mask_ids):
    centers = np.asarray(voxels.voxel_centers(grid, shape)).reshape(-1, 3)
    exp, ambiguous = [], []
    for c in centers:
        hit, z, margin = ray_hit(rects, c)
        u = F * c[:2] / c[2] + INTR.cx
        in_image = c[2] > 0 and np.all(u > -0.5) and np.all(u < S - 0.5)
        if not in_image or hit not in in_mask_ids:
            exp.append(NULL)
        elif abs(c[2] - z) <= tol:
            exp.append(SURFACE)
        elif c[2] > z + tol:
            exp.append(OCCLUDED)
        else:
            exp.append(NULL)
        ambiguous.append(margin < 1.0)  # pixel quantisation decides these
    return np.array(exp).reshape(shape), np.array(ambiguous).reshape(shape)


def classify(grid, shape, depth, mask, tol):
    fn = jax.jit(voxels.classify_voxels, static_argnames="shape")
    return np.asarray(fn(grid, shape, jnp.asarray(depth), jnp.asarray(mask), INTR, tol))


def test_config_validation_and_default_tolerance():
    with pytest.raises(InputError, match="three positive integers"):
        voxels.VoxelConfig(shape=(4, 4))
    with pytest.raises(InputError, match="depth_tolerance"):
        voxels.VoxelConfig(depth_tolerance=0.0)
    with pytest.raises(InputError, match="margins"):
        voxels.VoxelConfig(margin=-0.1)
    grid = voxels.make_grid(jnp.zeros(3), jnp.array([1.0, 2.0, 0.4]), (4, 4, 8))
    np.testing.assert_allclose(grid.voxel_size, [0.25, 0.5, 0.05])
    assert float(voxels.VoxelConfig().tolerance(grid)) == pytest.approx(0.025)
    assert float(voxels.VoxelConfig(depth_tolerance=0.01).tolerance(grid)) == pytest.approx(0.01)
    flat = voxels.make_grid(jnp.zeros(3), jnp.array([1.0, 1.0, 0.0]), (2, 2, 2))
    assert float(flat.voxel_size[2]) > 0
    centers = np.asarray(voxels.voxel_centers(grid, (4, 4, 8)))
    np.testing.assert_allclose(centers[0, 0, 0], [0.125, 0.25, 0.025])
    np.testing.assert_allclose(centers[-1, -1, -1], [0.875, 1.75, 0.375])


def test_plane_front_null_on_surface_behind_occluded():
    depth = np.ones((S, S), np.float32)
    shape = (6, 6, 8)
    grid = voxels.make_grid(jnp.array([-0.3, -0.3, 0.8]), jnp.array([0.3, 0.3, 1.2]), shape)
    state = classify(grid, shape, depth, np.ones((S, S), bool), 0.03)
    z = np.asarray(voxels.voxel_centers(grid, shape))[..., 2]
    np.testing.assert_array_equal(state[z < 0.97], NULL)
    np.testing.assert_array_equal(state[np.abs(z - 1.0) <= 0.03], SURFACE)
    np.testing.assert_array_equal(state[z > 1.03], OCCLUDED)
    assert (state == SURFACE).sum() == 6 * 6 * 2


def test_box_seen_from_the_front():
    rects = [(-0.1, 0.1, -0.1, 0.1, 0.8)]
    depth, ids = render(rects)
    mask = ids == 0
    cfg = voxels.VoxelConfig(shape=(12, 12, 10), depth_tolerance=0.012, margin=0.05, depth_margin=0.2)
    box = camera.object_box(camera.backproject(jnp.asarray(depth), INTR, jnp.asarray(mask)), cfg.depth_margin, cfg.margin)
    grid = voxels.make_grid(box.lo, box.hi, cfg.shape)
    state = classify(grid, cfg.shape, depth, mask, 0.012)
    exp, amb = expected_states(rects, grid, cfg.shape, 0.012, {0})
    np.testing.assert_array_equal(state[~amb], exp[~amb])
    assert {NULL, SURFACE, OCCLUDED} <= set(np.unique(exp[~amb]))
    assert (amb.mean()) < 0.3


def test_box_behind_a_box():
    near = (-0.1, 0.0, -0.05, 0.05, 0.5)
    far = (-0.15, 0.15, -0.1, 0.1, 0.9)
    rects = [near, far]
    depth, ids = render(rects)
    shape = (16, 10, 15)
    grid = voxels.make_grid(jnp.array([-0.16, -0.11, 0.45]), jnp.array([0.16, 0.11, 1.05]), shape)
    tol = 0.02
    centers = np.asarray(voxels.voxel_centers(grid, shape))
    # The far box's front face where the near box hides it.
    hidden = np.zeros(shape, bool)
    for idx in np.ndindex(shape):
        c = centers[idx]
        hit, _, margin = ray_hit(rects, c)
        hidden[idx] = abs(c[2] - 0.9) <= tol and hit == 0 and margin > 1.0
    assert hidden.sum() > 4

    # One object made of both boxes: the hidden part of the far box is occluded space.
    both = classify(grid, shape, depth, ids >= 0, tol)
    exp, amb = expected_states(rects, grid, shape, tol, {0, 1})
    np.testing.assert_array_equal(both[~amb], exp[~amb])
    np.testing.assert_array_equal(both[hidden], OCCLUDED)
    # Space between the boxes, in front of the far one, next to the near one, is empty.
    assert np.any((both == NULL) & (np.abs(centers[..., 2] - 0.7) < 0.05))

    # The far box alone (modal mask): what projects onto the near box is outside its mask.
    far_only = classify(grid, shape, depth, ids == 1, tol)
    exp, amb = expected_states(rects, grid, shape, tol, {1})
    np.testing.assert_array_equal(far_only[~amb], exp[~amb])
    np.testing.assert_array_equal(far_only[hidden], NULL)
    assert np.any(far_only == OCCLUDED) and np.any(far_only == SURFACE)


@pytest.mark.parametrize("missing", [np.nan, 0.0])
def test_missing_depth_is_null(missing):
    depth = np.ones((S, S), np.float32)
    depth[:, : S // 2] = missing  # the left half of the image has no depth
    shape = (8, 4, 6)
    grid = voxels.make_grid(jnp.array([-0.3, -0.1, 0.9]), jnp.array([0.3, 0.1, 1.2]), shape)
    state = classify(grid, shape, depth, np.ones((S, S), bool), 0.03)
    x = np.asarray(voxels.voxel_centers(grid, shape))[..., 0]
    np.testing.assert_array_equal(state[x < -0.01], NULL)
    assert np.any(state[x > 0.01] == SURFACE) and np.any(state[x > 0.01] == OCCLUDED)


def test_outside_image_and_behind_camera_are_null():
    depth = np.ones((S, S), np.float32)
    shape = (4, 4, 4)
    # Far to the side: projects outside the image.
    side = voxels.make_grid(jnp.array([5.0, -0.1, 0.9]), jnp.array([5.4, 0.1, 1.2]), shape)
    np.testing.assert_array_equal(classify(side, shape, depth, np.ones((S, S), bool), 0.05), NULL)
    # Behind the camera, mirrored through the centre: would project inside the image if z were ignored.
    behind = voxels.make_grid(jnp.array([-0.1, -0.1, -1.2]), jnp.array([0.1, 0.1, -0.9]), shape)
    np.testing.assert_array_equal(classify(behind, shape, depth, np.ones((S, S), bool), 0.05), NULL)


def test_box_sum_equals_direct_sum():
    rng = np.random.default_rng(0)
    shape = (5, 6, 7)
    vals = rng.uniform(size=shape).astype(np.float32)
    grid = voxels.make_grid(jnp.array([0.1, -0.2, 0.5]), jnp.array([0.6, 0.4, 1.2]), shape)
    sat = voxels.summed_area_table(jnp.asarray(vals))
    centers = np.asarray(voxels.voxel_centers(grid, shape))
    qc = rng.uniform([0.0, -0.3, 0.4], [0.7, 0.5, 1.3], size=(40, 3)).astype(np.float32)
    qh = rng.uniform(0.02, 0.3, size=(40, 3)).astype(np.float32)
    got = jax.vmap(lambda c, h: voxels.box_sum(sat, grid, c, h))(jnp.asarray(qc), jnp.asarray(qh))
    for c, h, g in zip(qc, qh, np.asarray(got)):
        inside = np.all(np.abs(centers - c) <= h, axis=-1)
        assert g == pytest.approx(vals[inside].sum(), abs=1e-4)
