"""Registering a scanned shape to one RGB-D view (completing a field with it: test_grasp.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
import pytest

from vimex_jax.errors import InputError
from vimex_jax.geometry import camera, register as reg, se3, starts
from vimex_jax.memory import shape_model
from vimex_jax.sim import make_object, make_scene

_register = jax.jit(reg.register, static_argnames=("config",))


def test_point_to_plane_steps_recover_a_small_motion():
    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.05, 0.06)
    model = shape_model(box, 800)
    angle, axis = np.radians(3.0), np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    t = np.array([0.002, -0.001, 0.003])
    scene = jnp.asarray(model.points @ rot.T + t, jnp.float32)
    r_hat, t_hat = jnp.eye(3), jnp.zeros(3)
    for _ in range(4):  # Gauss-Newton on known pairs converges in a few steps
        placed = jnp.asarray(model.points) @ r_hat.T + t_hat
        d_rot, d_t, _ = reg._plane_step(placed, jnp.asarray(model.normals) @ r_hat.T, scene, jnp.ones(800))
        r_hat, t_hat = d_rot @ r_hat, d_rot @ t_hat + d_t
    np.testing.assert_allclose(r_hat, rot, atol=1e-4)
    np.testing.assert_allclose(t_hat, t, atol=1e-5)


def test_point_to_plane_steps_recover_a_small_stretch():
    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.05, 0.06).translate((-0.02, -0.025, -0.03))
    model = jax.tree.map(jnp.asarray, shape_model(box, 800))
    scale = np.array([1.06, 0.95, 1.1])
    t = np.array([0.003, -0.002, 0.5])
    scene = jnp.asarray(np.asarray(model.points) * scale + t, jnp.float32)
    r_hat, t_hat, s_hat = jnp.eye(3), jnp.array([0.0, 0.0, 0.5]), jnp.ones(3)
    for _ in range(5):
        placed, normals = reg.place(model, reg.se3.pose(r_hat, t_hat), s_hat)
        stretch = (model.points * s_hat) * (normals @ r_hat)
        d_rot, d_t, d_log = reg._plane_step(placed, normals, scene, jnp.ones(800), stretch)
        r_hat, t_hat, s_hat = d_rot @ r_hat, d_rot @ t_hat + d_t, s_hat * jnp.exp(d_log)
    np.testing.assert_allclose(s_hat, scale, atol=1e-4)
    np.testing.assert_allclose(r_hat, np.eye(3), atol=1e-4)
    np.testing.assert_allclose(t_hat, t, atol=1e-5)


@pytest.mark.parametrize("m", [1, 300, 8192, 70000])
def test_nearest_is_the_brute_force_nearest_valid_point(m):
    """The packed-integer search (M ≤ 2¹⁶) and the argmin fallback against float64 brute
    force: the chosen point is valid, its distance is its own, and it is the nearest up to the
    search's 2⁻¹⁰ relative resolution of the squared distance; no valid point gives +inf."""
    rng = np.random.default_rng(m)
    a = rng.normal(size=(64, 3)).astype(np.float32)
    b = rng.normal(size=(m, 3)).astype(np.float32)
    ok = rng.random(m) > 0.3
    ok[0] = True
    idx, dist = (np.asarray(x) for x in jax.jit(reg._nearest)(jnp.asarray(a), jnp.asarray(b), jnp.asarray(ok)))
    assert ok[idx].all()
    d2 = ((a[:, None, :].astype(np.float64) - b[None].astype(np.float64)) ** 2).sum(-1)
    np.testing.assert_allclose(dist, np.sqrt(d2[np.arange(64), idx]), rtol=1e-5, atol=1e-6)
    best = np.where(ok[None], d2, np.inf).min(1)
    assert np.all(dist**2 <= best * (1 + 2.0**-9) + 1e-9)
    if m > 1:  # exact duplicates of the nearest: the lower index wins
        b2 = np.concatenate([b, b[idx[:1]]])
        got, _ = reg._nearest(jnp.asarray(a[:1]), jnp.asarray(b2), jnp.asarray(np.append(ok, True)))
        assert int(got[0]) == int(idx[0])
    none_idx, none_dist = reg._nearest(jnp.asarray(a), jnp.asarray(b), jnp.zeros(m, bool))
    assert np.all(np.isinf(np.asarray(none_dist)))


def test_start_rotations_are_rotations_that_cover_so3_evenly():
    rots = reg.start_rotations(64)
    assert rots.shape == (64, 3, 3)
    np.testing.assert_allclose(rots @ np.swapaxes(rots, 1, 2), np.broadcast_to(np.eye(3), rots.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-5)
    np.testing.assert_array_equal(rots, reg.start_rotations(64))  # deterministic
    # Every one of 5000 random rotations lies within 60 degrees of a start (64 uniform random
    # draws leave gaps of over 70 degrees).
    from scipy.spatial.transform import Rotation

    probe = Rotation.random(5000, random_state=1).as_matrix()
    cos = (np.einsum("aij,bij->ab", probe, rots) - 1) / 2
    assert np.degrees(np.arccos(np.clip(cos.max(axis=1), -1, 1))).max() < 60.0


def test_free_space_violation_counts_points_the_camera_saw_past():
    intr = camera.CameraIntrinsics(100.0, 100.0, 32.0, 32.0, 64, 64)
    depth = np.full((64, 64), 1.0, np.float32)
    depth[:, 40:] = 0.6  # a nearer surface on the right
    depth[:5, :5] = 0.0  # missing readings say nothing
    pts = np.array([
        [0.0, 0.0, 0.95],  # pixel (32, 32), 5 cm in front of the 1 m wall: seen past
        [0.0, 0.0, 1.05],  # behind the wall: hidden, fine
        [-0.3, -0.3, 1.0 - 0.05],  # in front of a missing reading: unknown, fine
        [0.076, 0.0, 0.95],  # pixel 40: its nearest neighbours are 0.6 m, so not flagged
        [0.0, 0.0, -1.0],  # behind the camera
    ], np.float32)
    pts[2] = [(2 - 32) * 0.95 / 100, (2 - 32) * 0.95 / 100, 0.95]
    pts[3] = [(39.5 - 32) * 0.95 / 100, 0.0, 0.95]
    valid = np.ones(len(pts), bool)
    share = reg.free_space_violation(jnp.asarray(pts), jnp.asarray(valid), jnp.asarray(depth), intr, 0.01)
    assert np.isclose(float(share), 1 / 5)
    valid[0] = False
    assert float(reg.free_space_violation(jnp.asarray(pts), jnp.asarray(valid), jnp.asarray(depth), intr, 0.01)) == 0.0


def test_inside_model_agrees_with_mesh_occupancy():
    obj = make_object("mug_red")
    model = shape_model((obj.vertices, obj.triangles), 4096)
    rng = np.random.default_rng(1)
    lo, hi = obj.vertices.min(0) - 0.01, obj.vertices.max(0) + 0.01
    pts = rng.uniform(lo, hi, size=(4000, 3)).astype(np.float32)
    pose = np.eye(4, dtype=np.float32)
    pose[:3, 3] = (0.1, -0.05, 0.7)
    got = np.asarray(reg.inside_model(jax.tree.map(jnp.asarray, model), jnp.asarray(pose), jnp.asarray(pts + pose[:3, 3])))
    truth = np.zeros(len(pts), bool)
    for c in range(obj.num_components):
        mesh = obj.component(c)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
        truth |= scene.compute_occupancy(o3d.core.Tensor(pts), nsamples=3).numpy().astype(bool)
    assert truth.sum() > 100  # the wall and the handle are in the box
    assert (got == truth).mean() > 0.97
    empty = model._replace(valid=np.zeros_like(model.valid))
    assert not np.any(np.asarray(reg.inside_model(jax.tree.map(jnp.asarray, empty), jnp.asarray(pose), jnp.asarray(pts))))
    # A stretched fit: the unstretched samples judge the stretched mesh's inside.
    scale = np.array([1.25, 0.85, 1.1], np.float32)
    stretched = np.asarray(reg.inside_model(jax.tree.map(jnp.asarray, model), jnp.asarray(pose),
                                            jnp.asarray(pts * scale + pose[:3, 3]), scale=jnp.asarray(scale)))
    np.testing.assert_array_equal(stretched, got)  # the same points, stretched with the mesh
    wide = np.asarray(reg.inside_model(jax.tree.map(jnp.asarray, model), jnp.asarray(pose),
                                       jnp.asarray(pts + pose[:3, 3]), scale=jnp.asarray(scale)))
    assert (wide != truth).mean() > 0.05  # and not the unstretched mesh's


def test_inside_grid_agrees_with_the_direct_sum_away_from_the_surface():
    obj = make_object("mug_red")
    model = jax.tree.map(jnp.asarray, reg.subsample(shape_model((obj.vertices, obj.triangles), 8192), 2048))
    rng = np.random.default_rng(2)
    lo, hi = obj.vertices.min(0) - 0.02, obj.vertices.max(0) + 0.02
    pts = rng.uniform(lo, hi, size=(6000, 3)).astype(np.float32)
    pose = np.asarray(se3.pose(jnp.asarray(se3.rotation_about_axis(jnp.array([0.0, 0.6, 0.8]), 0.7)),
                               jnp.array([0.1, -0.05, 0.7])))
    scale = jnp.array([1.2, 0.9, 1.05])
    grid = jax.jit(reg.winding_grid)(model)
    for s in (None, scale):
        x = jnp.asarray((pts * (1.0 if s is None else np.asarray(s))) @ pose[:3, :3].T + pose[:3, 3])
        direct = np.asarray(reg.inside_model(model, jnp.asarray(pose), x, scale=s))
        table = np.asarray(reg.inside_grid(grid, jnp.asarray(pose), x, scale=s))
        assert direct.sum() > 200 and (table == direct).mean() > 0.995
        # Where they differ, the point lies within two node spacings of the surface.
        near = np.min(np.linalg.norm(pts[table != direct, None] - np.asarray(model.points)[None], axis=-1), axis=1)
        assert np.all(near < 2.0 * float(np.max(grid.spacing)))
    # Beyond the grid is outside, and a scan without samples holds nothing.
    far = jnp.asarray(pose[:3, 3] + np.array([[0.5, 0.0, 0.0]], np.float32))
    assert not bool(reg.inside_grid(grid, jnp.asarray(pose), far)[0])
    empty = jax.jit(reg.winding_grid)(model._replace(valid=jnp.zeros_like(model.valid)))
    assert not np.any(np.asarray(reg.inside_grid(empty, jnp.eye(4), jnp.asarray(pts))))
    with pytest.raises(InputError, match="nodes per axis"):
        reg.winding_grid(model, nodes=5)


@pytest.fixture(scope="module")
def drill_view():
    scene = make_scene(["drill_red"], seed=3)
    return scene, scene.intrinsics.to_camera()


# The tests without a table fit from 128 evenly spread start rotations: the drill's pose is still
# found (the nearest start lies within the fit's reach).
FAST = reg.RegisterConfig(starts=128, rest_starts=0)


def _fit(scene, intr, name, stretch=(1.0, 1.0, 1.0), config=FAST, samples=2048):
    """Register ``name``'s scan, its mesh shrunk by ``stretch`` (so the fit must stretch it back)."""
    obj = make_object(name)
    model = jax.tree.map(jnp.asarray, shape_model((obj.vertices / np.asarray(stretch), obj.triangles), samples))
    mask = jnp.asarray(scene.object_ids == 0)
    return jax.tree.map(np.asarray, _register(model, jnp.asarray(scene.depth, jnp.float32), mask, intr,
                                              jax.random.key(0), config))


def _angle(a, b):
    return np.degrees(np.arccos(np.clip((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2, -1, 1)))


def test_register_recovers_the_pose_of_the_scanned_object(drill_view):
    scene, intr = drill_view
    fit = _fit(scene, intr, "drill_red")
    truth = scene.objects[0].object_to_camera
    assert fit.ok and fit.inliers > 0.9 and fit.violation < 0.01
    assert _angle(fit.pose, truth) < 3.0 and np.linalg.norm(fit.pose[:3, 3] - truth[:3, 3]) < 0.005
    np.testing.assert_array_equal(fit.scale, 1.0)  # rigid by default


def test_screening_keeps_the_fit_of_the_full_search(drill_view):
    """Screening the starts (the best 32 of 128 go on to the coarse fits) lands on the pose
    the coarse fits from every start find; screening down to 1 start of 128 is still a fit
    (the truth lies over 30° from the identity, so it shows the screen ranks the starts)."""
    scene, intr = drill_view
    full = _fit(scene, intr, "drill_red", config=reg.RegisterConfig(starts=128, rest_starts=0, screen=128))
    screened = _fit(scene, intr, "drill_red", config=reg.RegisterConfig(starts=128, rest_starts=0, screen=32))
    assert full.ok and screened.ok
    assert _angle(screened.pose, full.pose) < 0.5
    assert np.linalg.norm(screened.pose[:3, 3] - full.pose[:3, 3]) < 0.001
    truth = scene.objects[0].object_to_camera
    assert _angle(np.eye(4), truth) > 30.0
    one = _fit(scene, intr, "drill_red", config=reg.RegisterConfig(starts=128, rest_starts=0, screen=1))
    assert one.ok and _angle(one.pose, truth) < 3.0


def test_a_subsampled_first_third_of_the_refinement_lands_on_the_full_fit(drill_view):
    """With 8192 samples, the refinement's first third against a quarter of them (the
    default ``refine_points``) and against all of them end at the same pose: the last two
    thirds run against every sample either way."""
    scene, intr = drill_view
    truth = scene.objects[0].object_to_camera
    quarter = _fit(scene, intr, "drill_red", config=FAST, samples=8192)
    full = _fit(scene, intr, "drill_red", config=reg.RegisterConfig(starts=128, rest_starts=0, refine_points=0), samples=8192)
    assert FAST.refine_points == 2048 and quarter.ok and full.ok
    assert _angle(quarter.pose, full.pose) < 0.5 and np.linalg.norm(quarter.pose[:3, 3] - full.pose[:3, 3]) < 0.001
    assert _angle(quarter.pose, truth) < 3.0 and np.linalg.norm(quarter.pose[:3, 3] - truth[:3, 3]) < 0.005


@pytest.mark.slow
def test_a_scale_range_fits_a_scan_of_other_proportions(drill_view):
    """The scan is the drill shrunk by 12 % along its length and grown by 8 % in height: a
    rigid fit explains few of the seen points and lands centimetres off, a stretched one
    recovers the pose and the stretch."""
    scene, intr = drill_view
    stretch = (1.12, 1.0, 0.92)
    truth = scene.objects[0].object_to_camera
    rigid = _fit(scene, intr, "drill_red", stretch)
    assert rigid.inliers < 0.9 and np.linalg.norm(rigid.pose[:3, 3] - truth[:3, 3]) > 0.01
    fit = _fit(scene, intr, "drill_red", stretch, reg.RegisterConfig(scale_range=0.25))
    assert fit.ok and fit.inliers > 0.9 and fit.violation < 0.01
    assert _angle(fit.pose, truth) < 3.0 and np.linalg.norm(fit.pose[:3, 3] - truth[:3, 3]) < 0.005
    np.testing.assert_allclose(fit.scale, stretch, atol=0.03)
    # The range bounds the stretch: 5 % cannot reach 12 %.
    assert np.all(_fit(scene, intr, "drill_red", stretch, reg.RegisterConfig(scale_range=0.05)).scale <= 1.05 + 1e-5)


def _table_plane(scene):
    """The scene's table as a camera-frame plane (n, offset), camera on the positive side."""
    world_from_camera = np.linalg.inv(scene.camera_pose)
    return jnp.asarray(world_from_camera[2], jnp.float32)


@pytest.mark.slow
def test_the_support_plane_holds_a_stretched_fit_on_the_table():
    """The red mug's scan fitted to the blue mug, 21 % taller: seen from above, its rim and inner
    wall alone let a stretched fit settle short of the table; with the table given, the fit
    stands on it at the blue mug's height. A plane the object does not reach changes nothing."""
    scene = make_scene(["mug_blue"], seed=1)
    intr = scene.intrinsics.to_camera()
    red = make_object("mug_red")
    model = jax.tree.map(jnp.asarray, shape_model((red.vertices, red.triangles), 4096))
    depth, mask = jnp.asarray(scene.depth, jnp.float32), jnp.asarray(scene.object_ids == 0)
    config = reg.RegisterConfig(scale_range=0.2)
    plane = _table_plane(scene)
    fit = jax.tree.map(np.asarray, _register(model, depth, mask, intr, jax.random.key(0), config, plane))
    truth = scene.objects[0].object_to_camera
    assert fit.ok
    placed, _ = reg.place(model, jnp.asarray(fit.pose), jnp.asarray(fit.scale))
    foot = np.min(scene.table_height(np.asarray(placed)))
    assert abs(foot) < 0.004, f"the fit's foot is {foot * 1000:.1f} mm off the table"
    assert fit.scale[2] > 1.15  # the height stretched towards 0.115 / 0.095
    assert np.linalg.norm(fit.pose[:3, 3] - truth[:3, 3]) < 0.008
    # The same plane 5 cm lower: the object does not stand on it, so it is not held to it (held,
    # it would move 5 cm down) and the fit scores as the plain one does. Without the table the
    # best-scoring fit is a short one floating above it; the search from every start finds it
    # (the screened one, as the default, misses it here and happens to land on the table), so
    # these comparisons use every one of 768 evenly spread starts. Near-equal fits of this mug
    # may swap under the float noise of the zero-weight plane rows, so the fits are compared by
    # score and height.
    config = reg.RegisterConfig(scale_range=0.2, starts=768, rest_starts=0, screen=768)

    def run(support=None):
        f = jax.tree.map(np.asarray, _register(model, depth, mask, intr, jax.random.key(0), config, support))
        feet = scene.table_height(np.asarray(reg.place(model, jnp.asarray(f.pose), jnp.asarray(f.scale))[0]))
        return f, np.min(feet), (1 - f.inliers) + config.violation_weight * f.violation

    plain, plain_foot, plain_score = run()
    assert plain.ok and plain_foot > 0.02  # without the table, this fit floats above it (the short one)
    for support in (plane.at[3].add(0.05), jnp.array([0.0, 0.0, 0.0, 1.0])):  # 5 cm lower; no plane
        other, foot, score = run(support)
        assert other.ok and foot > 0.02 and abs(score - plain_score) < 0.01


def _box_model(extents, samples=4096):
    box = o3d.geometry.TriangleMesh.create_box(*extents)
    return jax.tree.map(jnp.asarray, shape_model((np.asarray(box.vertices), np.asarray(box.triangles)), samples))


def test_rest_sides_of_a_box_are_its_faces_steadiest_first():
    """A 4 × 6 × 20 cm box stands on any face. Its steadiest side is a broad flank (margin 3
    cm, half its width), then the other flank pair or the ends (2 cm); every side found is a
    face's outward normal, the sides are distinct, and a box has no seventh side."""
    model = _box_model((0.04, 0.06, 0.20))
    sides = starts.scan_rest_sides(model, count=7)
    down, found = np.asarray(sides.down), np.asarray(sides.found)
    assert found[:6].all() and not found[6]
    assert abs(down[0][0]) > 0.99  # ±x: the 6 × 20 cm face, the broadest margin
    assert np.all(np.max(np.abs(down[:6]), axis=1) > 0.99)  # each along an axis
    np.testing.assert_allclose(np.sort(np.abs(down[:6]).argmax(1)), [0, 0, 1, 1, 2, 2])
    assert np.all(np.max(np.abs(down[:6] @ down[:6].T - np.eye(6)), axis=1) < 1.01)  # no side twice
    assert len({tuple(np.round(d)) for d in down[:6]}) == 6
    # The box turned and moved: the same sides, turned.
    turn = np.asarray(se3.rotation_about_axis(jnp.array([0.2, 0.9, -0.4]) / np.linalg.norm([0.2, 0.9, -0.4]), 0.7))
    moved = model._replace(points=model.points @ turn.T + 0.3, normals=model.normals @ turn.T)
    turned = np.asarray(starts.scan_rest_sides(moved, count=7).down)[:6]
    assert np.all(np.max(turned @ (down[:6] @ turn.T).T, axis=0) > 0.999)  # (ties of margin in any order)


def test_rest_sides_leave_out_a_side_whose_centroid_overhangs():
    """An L of two boxes: lying on the short leg's end, its centroid lies beyond that end, so
    that side is not a rest; the long leg's faces and the L's flanks are."""
    a = o3d.geometry.TriangleMesh.create_box(0.20, 0.04, 0.02)  # the long leg along x
    b = o3d.geometry.TriangleMesh.create_box(0.02, 0.04, 0.06).translate((0.0, 0.0, 0.02))  # short leg up
    mesh = a + b
    model = jax.tree.map(jnp.asarray, shape_model((np.asarray(mesh.vertices), np.asarray(mesh.triangles)), 4096))
    sides = starts.scan_rest_sides(model, count=6)
    down = np.asarray(sides.down)[np.asarray(sides.found)]
    assert not np.any(down @ np.array([0.0, 0.0, 1.0]) > 0.95)  # standing on the short leg's top end
    assert np.any(down @ np.array([0.0, 0.0, -1.0]) > 0.99)  # the long leg's underside
    assert np.any(np.abs(down @ np.array([0.0, 1.0, 0.0])) > 0.99)  # a flank of the L


def test_rest_starts_stand_each_side_on_the_plane_turned_evenly():
    model = _box_model((0.04, 0.06, 0.20))
    up = jnp.asarray(np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5]), jnp.float32)
    sides = starts.scan_rest_sides(model)
    rots, found = starts.rest_starts(sides, up, 48)
    rots, down = np.asarray(rots).reshape(8, 6, 3, 3), np.asarray(sides.down)
    np.testing.assert_array_equal(np.asarray(found), np.repeat(np.asarray(sides.found), 6))  # a box has 6 sides
    np.testing.assert_allclose(np.einsum("rtij,rj->rti", rots, down)[:6], np.broadcast_to(-np.asarray(up), (6, 6, 3)),
                               atol=1e-5)
    np.testing.assert_allclose(np.einsum("rtij,rtkj->rtik", rots, rots), np.broadcast_to(np.eye(3), (8, 6, 3, 3)),
                               atol=1e-5)
    # Successive turns differ by 60° about the plane's normal.
    step = np.einsum("rtji,rtjk->rtik", rots[:, :-1], rots[:, 1:])  # R_t^T R_(t+1), in the model frame
    assert np.allclose([_angle(s, np.eye(3)) for s in step.reshape(-1, 3, 3)], 60.0, atol=0.1)


@pytest.mark.slow
def test_rest_starts_find_an_object_on_the_table_from_few_starts(drill_view):
    """The drill stands on the table: 72 starts, 64 of them on its sides turned in 45° steps,
    find its pose."""
    scene, intr = drill_view
    obj = make_object("drill_red")
    model = jax.tree.map(jnp.asarray, shape_model((obj.vertices, obj.triangles), 2048))
    config = reg.RegisterConfig(starts=72, screen=16, rest_starts=64)
    fit = jax.tree.map(np.asarray, _register(model, jnp.asarray(scene.depth, jnp.float32),
                                              jnp.asarray(scene.object_ids == 0), intr, jax.random.key(0), config,
                                              _table_plane(scene), starts.scan_rest_sides(model)))
    truth = scene.objects[0].object_to_camera
    assert fit.ok and _angle(fit.pose, truth) < 3.0 and np.linalg.norm(fit.pose[:3, 3] - truth[:3, 3]) < 0.005


def test_register_refuses_a_scan_of_another_object(drill_view):
    scene, intr = drill_view
    fit = _fit(scene, intr, "pan_black")
    assert not fit.ok
    empty = jax.tree.map(np.asarray, _register(
        jax.tree.map(jnp.asarray, shape_model((make_object("drill_red").vertices, make_object("drill_red").triangles), 2048)),
        jnp.asarray(scene.depth, jnp.float32), jnp.zeros(scene.depth.shape, bool), intr, jax.random.key(0), FAST))
    assert not empty.ok and np.all(np.isfinite(empty.pose))


def test_register_config_refuses_bad_values():
    with pytest.raises(InputError, match="starts"):
        reg.RegisterConfig(starts=0)
    with pytest.raises(InputError, match="rest_starts must be a multiple of 8"):
        reg.RegisterConfig(starts=128, rest_starts=128)
    with pytest.raises(InputError, match="rest_starts must be a multiple of 8"):
        reg.RegisterConfig(rest_starts=12)
    with pytest.raises(InputError, match="screen"):
        reg.RegisterConfig(screen=0)
    with pytest.raises(InputError, match="trim_end"):
        reg.RegisterConfig(trim_start=0.01, trim_end=0.02)
    for bad in (-0.1, 1.5):
        with pytest.raises(InputError, match="scale_range"):
            reg.RegisterConfig(scale_range=bad)
    with pytest.raises(InputError, match="support_weight"):
        reg.RegisterConfig(support_weight=-1.0)
    with pytest.raises(InputError, match="support_points"):
        reg.RegisterConfig(support_points=0)
    for bad in (-1, 2.5):
        with pytest.raises(InputError, match="refine_points"):
            reg.RegisterConfig(refine_points=bad)


def test_shape_model_spreads_unit_normal_points_whose_areas_sum_to_the_mesh():
    box = o3d.geometry.TriangleMesh.create_box(0.02, 0.03, 0.04)
    model = shape_model(box, 600)
    assert model.points.shape == (600, 3) and model.valid.all()
    np.testing.assert_allclose(np.linalg.norm(model.normals, axis=1), 1.0, atol=1e-5)
    assert np.isclose(model.areas.sum(), 2 * (0.02 * 0.03 + 0.02 * 0.04 + 0.03 * 0.04), rtol=1e-5)
    # Every point on a face, its normal that face's outward axis.
    lo, hi = np.zeros(3), np.array([0.02, 0.03, 0.04])
    on_face = np.isclose(model.points, lo, atol=1e-6) | np.isclose(model.points, hi, atol=1e-6)
    assert on_face.any(axis=1).all()
    axis = np.abs(model.normals).argmax(1)
    assert on_face[np.arange(600), axis].all()
    with pytest.raises(InputError, match="count"):
        shape_model(box, 0)
