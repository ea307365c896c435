"""Grasp evaluation against ground-truth meshes, on hand-placed grasps with known answers."""

import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.grasp.gripper import GripperConfig
from vimex_jax.sim import evaluate as E
from vimex_jax.sim import objects as O
from vimex_jax.sim import render as R
from vimex_jax.sim import scenes as S

STYLE = O.PartStyle((0.8, 0.2, 0.2), (0.2, 0.2, 0.8), "stripes", 50.0, 0.5)
SMALL = R.default_intrinsics(160, 120, 150.0)  # the verdicts use meshes, not pixels


def _bar():
    """12 × 4 × 3 cm bar on the table, split at x = 0 into "left" (x < 0) and "right"."""
    return O.assemble(
        "test",
        "bar",
        ("left", "right"),
        (STYLE, STYLE),
        [(0, O.box((0.06, 0.04, 0.03), (-0.03, 0, 0.015))), (1, O.box((0.06, 0.04, 0.03), (0.03, 0, 0.015)))],
    )


def _cylinder():
    """Radius 2 cm, height 6 cm, 64 facets (facet normals within 2.9° of radial)."""
    return O.assemble("test", "can", ("body",), (STYLE,), [(0, O.lathe([(0, 0), (0.02, 0), (0.02, 0.06), (0, 0.06)], 64))])


def _cube():
    """A 4 cm cube of one part."""
    return O.assemble("test", "cube", ("body",), (STYLE,), [(0, O.box((0.04, 0.04, 0.04), (0, 0, 0.02)))])


@pytest.fixture(scope="module")
def scene():
    """Object 0: the bar at the origin; 1: the cylinder at y = 0.15; 2: the cube at y = -0.15."""
    poses = np.stack([S.yaw_pose(0.0), S.yaw_pose(0.0, 0.0, 0.15), S.yaw_pose(0.0, 0.0, -0.15)])
    camera = S.look_at([0.0, -0.6, 0.5], [0.0, 0.0, 0.03])
    return S.compose_scene([_bar(), _cylinder(), _cube()], poses, camera, SMALL)


def top_down(scene, x, y, height, closing_deg, offset=0.0):
    """Gripper→camera pose approaching straight down (gripper z = world -z), closing along
    world angle ``closing_deg`` in the table plane, origin shifted by ``offset`` along gripper y."""
    a = np.deg2rad(closing_deg)
    gx = np.array([np.cos(a), np.sin(a), 0.0])
    gz = np.array([0.0, 0.0, -1.0])
    gy = np.cross(gz, gx)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([gx, gy, gz], 1)
    pose[:3, 3] = np.array([x, y, height]) + offset * gy
    return scene.camera_pose @ pose


def to_world(scene, p):
    return p @ np.linalg.inv(scene.camera_pose)[:3, :3].T + np.linalg.inv(scene.camera_pose)[:3, 3]


def test_centred_grasp_across_the_bar_succeeds(scene):
    r = E.evaluate_grasp(scene, top_down(scene, -0.03, 0, 0.015, 90), 0.06, 0, "left")
    assert r.antipodal and r.collision_free and r.on_part and r.success
    np.testing.assert_allclose(r.cone_angles, 0.0, atol=1e-3)
    world = to_world(scene, r.contacts)
    # The -x finger (at world y = -3 cm) meets the face y = -2 cm, the +x finger the face y = +2 cm.
    np.testing.assert_allclose(world[:, 1], [-0.02, 0.02], atol=1e-5)
    assert np.all((world[:, 0] > -0.0401) & (world[:, 0] < -0.0199))  # within the pad's extent
    np.testing.assert_allclose(to_world(scene, r.contact_normals) - to_world(scene, 0 * r.contact_normals),
                               [[0, -1, 0], [0, 1, 0]], atol=1e-5)
    assert r.contact_objects.tolist() == [0, 0] and r.contact_parts.tolist() == [0, 0]


def test_rotated_45_degrees_is_not_antipodal_with_mu_04(scene):
    # Closing along the cube's diagonal, the pads first meet two opposite vertical edges. The
    # faces there are 45° off the closing line; the top corners (inside the pads' reach) have
    # normals (±1, ±1, 1)/√3, arccos(√(2/3)) = 35.26° off: the best of the patch.
    pose = top_down(scene, 0, -0.15, 0.02, 45)
    r = E.evaluate_grasp(scene, pose, 0.075, 2, "body")
    np.testing.assert_allclose(r.cone_angles, np.arccos(np.sqrt(2 / 3)), atol=1e-6)
    world = to_world(scene, r.contacts)
    np.testing.assert_allclose(world, [[-0.02, -0.17, 0.04], [0.02, -0.13, 0.04]], atol=1e-6)
    assert not r.antipodal and r.collision_free and not r.success
    # atan(0.75) = 36.9° > 35.3°: with more friction the same contacts hold.
    assert E.evaluate_grasp(scene, pose, 0.075, 2, "body", mu=0.75).antipodal
    assert not E.evaluate_grasp(scene, pose, 0.075, 2, "body", mu=0.7).antipodal  # 35.0°
    # 0.3 rad < atan(0.4) = 0.381 rad: a slightly rotated grasp still holds.
    r = E.evaluate_grasp(scene, top_down(scene, -0.03, 0, 0.015, 90 + np.degrees(0.3)), 0.07, 0, "left")
    np.testing.assert_allclose(r.cone_angles, 0.3, atol=1e-4)
    assert r.antipodal


def test_finger_through_the_table_collides(scene):
    r = E.evaluate_grasp(scene, top_down(scene, -0.03, 0, 0.0, 90), 0.06, 0, "left")
    assert r.antipodal and r.on_part  # the contacts themselves are fine
    assert r.colliding_points == 0 and r.below_table_points > 0
    assert not r.collision_free and not r.success


def test_too_narrow_opening_starts_inside_the_object(scene):
    r = E.evaluate_grasp(scene, top_down(scene, -0.03, 0, 0.015, 90), 0.03, 0, "left")
    assert r.colliding_points > 0 and not r.collision_free
    assert not r.antipodal  # the pads start inside: they meet back faces


def test_wrong_part_is_not_on_part(scene):
    pose = top_down(scene, -0.03, 0, 0.015, 90)
    r = E.evaluate_grasp(scene, pose, 0.06, 0, "right")
    assert r.antipodal and r.collision_free and not r.on_part and not r.success
    r = E.evaluate_grasp(scene, top_down(scene, 0.03, 0, 0.015, 90), 0.06, 0, 1)
    assert r.on_part and r.success and r.contact_parts.tolist() == [1, 1]


def test_contact_with_another_object_is_not_antipodal_on_the_target(scene):
    r = E.evaluate_grasp(scene, top_down(scene, -0.03, 0, 0.015, 90), 0.06, 1, "body")
    assert r.contact_objects.tolist() == [0, 0]
    assert not r.antipodal and not r.on_part


@pytest.mark.parametrize(
    "offset, angle_deg, antipodal",
    [(0.0, 0.0, True), (0.015, np.degrees(np.arcsin(0.005 / 0.02)), True), (0.02, 30.0, False)],
)
def test_cylinder_grasps_against_hand_computed_contact_angles(scene, offset, angle_deg, antipodal):
    # Pad rays sit at gripper y ∈ {0, ±5, ±10} mm; the one nearest the axis (offset - 10 mm, or
    # the centre) touches first, at angle asin(d / r) from the normal. Facets add up to 2.9°.
    r = E.evaluate_grasp(scene, top_down(scene, 0, 0.15, 0.03, 0, offset), 0.07, 1, "body")
    np.testing.assert_allclose(np.degrees(r.cone_angles), angle_deg, atol=3.0)
    assert bool(r.antipodal) == antipodal
    assert r.collision_free


def test_batch_equals_single_evaluations(scene):
    poses = np.stack(
        [
            top_down(scene, -0.03, 0, 0.015, 90),
            top_down(scene, -0.03, 0, 0.015, 135),
            top_down(scene, -0.03, 0, 0.0, 90),
            top_down(scene, 0, 0.15, 0.03, 0, 0.02),
            top_down(scene, 0.3, 0.3, 0.05, 0),  # nothing between the fingers
        ]
    )
    widths = np.array([0.06, 0.08, 0.06, 0.07, 0.05])
    evaluator = E.GraspEvaluator(scene, GripperConfig(), mu=0.4)
    batch = evaluator.evaluate(poses, widths, 0, "left")
    for g in range(len(poses)):
        single = E.evaluate_grasp(scene, poses[g], widths[g], 0, "left")
        for name, a, b in zip(E.GraspEval._fields, batch, single):
            np.testing.assert_allclose(np.asarray(a)[g], b, err_msg=name, atol=1e-9)
    assert batch.contact_found[4].tolist() == [False, False] and not batch.antipodal[4]
    assert np.all(batch.cone_angles[4] == np.pi) and np.all(batch.contacts[4] == 0)


def _frame(gz, gx, origin):
    gz, gx = np.asarray(gz, float) / np.linalg.norm(gz), np.asarray(gx, float) / np.linalg.norm(gx)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([gx, np.cross(gz, gx), gz], 1)
    pose[:3, 3] = origin
    return pose


def _part_vertices(obj, name):
    return obj.vertices[np.unique(obj.triangles[obj.triangle_parts == obj.part_index(name)])]


def reference_grasp(obj, part):
    """A grasp (object-frame pose, width) on a benchmark part, built from the part's geometry."""
    v = _part_vertices(obj, part)
    lo, hi = v.min(0), v.max(0)
    if (obj.category, part) == ("mug", "body"):
        # From the side opposite the handle, across the diameter at mid-height.
        radius = np.linalg.norm(v[:, :2], axis=1).max()
        return _frame((1, 0, 0), (0, 1, 0), (-0.01, 0, 0.5 * hi[2])), 2 * radius + 0.006
    if (obj.category, part) == ("mug", "handle"):
        # At the handle's outermost point, approaching the mug, closing across the handle.
        apex = v[np.argmax(v[:, 0])]
        return _frame((-1, 0, 0), (0, 1, 0), (apex[0] - 0.004, 0, 0.5 * (lo[2] + hi[2]))), 0.04
    if (obj.category, part) == ("pan", "body"):
        # Pinch the rim opposite the handle, along the slanted wall, closing across it.
        r = np.linalg.norm(v[:, :2], axis=1)
        top, bottom = r.max(), r[v[:, 2] < 1e-6].max()
        down = np.array([top - bottom, 0, -hi[2]])  # along the wall at azimuth π, downwards
        rim = np.array([-top + 0.002, 0, hi[2]])  # mid-wall (the wall is 4 mm thick)
        return _frame(down, (-down[2], 0, down[0]), rim + 0.012 * down / np.linalg.norm(down)), 0.03
    if (obj.category, part) == ("pan", "handle"):
        axis = np.array([np.cos(0.12), 0.0, np.sin(0.12)])
        gz = -np.cross(axis, [0.0, 1.0, 0.0])
        return _frame(gz if gz[2] < 0 else -gz, (0, 1, 0), 0.5 * (lo + hi)), 0.05
    if (obj.category, part) == ("drill", "handle"):
        return _frame((-np.cos(0.2), 0, np.sin(0.2)), (0, 1, 0), 0.5 * (lo + hi)), 0.05
    if (obj.category, part) == ("drill", "top"):
        barrel = v[v[:, 0] < hi[0] - 0.05]  # without the chuck
        centre = 0.5 * (barrel.min(0) + barrel.max(0))
        x = barrel[:, 0].min() + 0.8 * np.ptp(barrel[:, 0])
        return _frame((0, 0, -1), (0, 1, 0), (x, 0, centre[2])), np.ptp(barrel[:, 1]) + 0.012
    raise AssertionError(part)


@pytest.mark.parametrize("name", O.instance_names())
def test_every_benchmark_part_of_every_instance_admits_a_successful_grasp(name):
    obj = O.make_object(name)
    sc = S.make_scene([obj], seed=5, intrinsics=SMALL)
    first, second = S.BENCHMARK_PARTS[obj.category]
    for part, other in ((first, second), (second, first)):
        grasp, width = reference_grasp(obj, part)
        pose = sc.objects[0].object_to_camera @ grasp
        r = E.evaluate_grasp(sc, pose, width, 0, part)
        assert r.success, (part, r)
        assert not E.evaluate_grasp(sc, pose, width, 0, other).on_part
        if (obj.category, part) == ("pan", "handle"):
            # The handle section is 25 mm / 22 mm wide across (rounded rectangle / ellipse).
            expected = 0.025 if name == "pan_black" else 0.022
            np.testing.assert_allclose((r.contacts[1] - r.contacts[0]) @ pose[:3, 0], expected, atol=1e-4)


def test_bad_inputs_raise_input_errors(scene):
    pose = top_down(scene, -0.03, 0, 0.015, 90)
    with pytest.raises(InputError, match=r"widths must be in \(0, 0.08\]"):
        E.evaluate_grasp(scene, pose, 0.09, 0, "left")
    with pytest.raises(InputError, match="widths must be"):
        E.evaluate_grasp(scene, pose, 0.0, 0, "left")
    with pytest.raises(InputError, match="4x4"):
        E.evaluate_grasp(scene, pose[:3], 0.05, 0, "left")
    bad = pose.copy()
    bad[:3, :3] *= 2
    with pytest.raises(InputError, match="rotation"):
        E.evaluate_grasp(scene, bad, 0.05, 0, "left")
    with pytest.raises(InputError, match="out of range"):
        E.evaluate_grasp(scene, pose, 0.05, 3, "left")
    with pytest.raises(InputError, match="no part 'lid'"):
        E.evaluate_grasp(scene, pose, 0.05, 0, "lid")
    with pytest.raises(InputError, match="mu must be"):
        E.GraspEvaluator(scene, mu=-1)
