"""Gripper geometry: collision points, box distances, point collisions and the mesh; presets."""

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax.cli import GRIPPER_NAMES, add_gripper_option, gripper_from
from vimex_jax.errors import InputError
from vimex_jax.geometry import se3
from vimex_jax.grasp.gripper import (
    GRIPPERS,
    GripperConfig,
    box_distance,
    collides_with_points,
    gripper_boxes,
    gripper_mesh,
    gripper_points,
    load_gripper,
    to_open3d,
)

CFG = GripperConfig()


def test_points_sample_the_faces_at_the_opening():
    width = 0.05
    pts = np.asarray(gripper_points(CFG, width))
    assert pts.shape == (CFG.num_points, 3)
    # Every point lies on the surface of the solid: distance 0 to the nearest box...
    assert np.allclose(box_distance(gripper_boxes(CFG, width), jnp.asarray(pts)), 0.0, atol=1e-7)
    n_finger = (pts.shape[0] - 354) // 2  # the 21x5x5 palm lattice has 525 - 19*3*3 = 354 face points
    fingers = pts[: 2 * n_finger]
    # ... and the finger points sit exactly on the 3 x-planes of each finger: inner face at ±w/2.
    left, right = fingers[:n_finger], fingers[n_finger:]
    assert np.allclose(np.unique(left[:, 0]), [-0.035, -0.030, -0.025], atol=1e-7)
    assert np.allclose(np.unique(right[:, 0]), [0.025, 0.030, 0.035], atol=1e-7)
    # Fingers span z in [tip - length, tip] = [-0.035, 0.01]; the palm the 2 cm behind them.
    assert np.isclose(fingers[:, 2].min(), -0.035) and np.isclose(fingers[:, 2].max(), 0.01)
    palm = pts[2 * n_finger :]
    assert np.isclose(palm[:, 2].min(), -0.055) and np.isclose(palm[:, 2].max(), -0.035)
    assert np.isclose(np.abs(palm[:, 0]).max(), 0.05)  # palm_width = 0.08 + 2 * 0.01


def test_box_distance_hand_computed():
    boxes = gripper_boxes(CFG, 0.04)
    points = jnp.array(
        [
            [0.0, 0.0, 0.0],  # centre between the pads: 2 cm to either inner face
            [0.0, 0.0, -0.04],  # inside the palm
            [0.0, 0.03, 0.02],  # beyond the tips, off to +y: to the nearest tip edge
            [0.025, 0.0, -0.01],  # inside the +x finger
        ]
    )
    tip_edge = np.hypot(0.02, np.hypot(0.03 - 0.01, 0.02 - 0.01))
    expected = [0.02, 0.0, tip_edge, 0.0]
    np.testing.assert_allclose(box_distance(boxes, points), expected, atol=1e-7)


def test_collisions_follow_the_pose_and_ignore_padding():
    rot = se3.rotation_about_axis(jnp.array([0.0, 1.0, 0.0]), jnp.pi / 2)
    pose = se3.pose(rot, jnp.array([0.1, 0.0, 0.5]))
    # Gripper point (0.025, 0, 0) is inside the +x finger at width 0.04.
    inside = se3.transform_points(pose, jnp.array([[0.025, 0.0, 0.0]]))
    far = jnp.array([[0.1, 0.0, 0.3]])
    pts = jnp.concatenate([inside, far])
    hit = collides_with_points(CFG, pose, 0.04, pts, jnp.array([True, True]), 0.005)
    padded = collides_with_points(CFG, pose, 0.04, pts, jnp.array([False, True]), 0.005)
    assert bool(hit) and not bool(padded)
    # 4 mm outside the inner face (towards the centre): inside a 5 mm radius, not a 3 mm one.
    near = se3.transform_points(pose, jnp.array([[0.016, 0.0, 0.0]]))
    assert bool(collides_with_points(CFG, pose, 0.04, near, jnp.array([True]), 0.005))
    assert not bool(collides_with_points(CFG, pose, 0.04, near, jnp.array([True]), 0.003))


def _signed_volume(verts, tris):
    a, b, c = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def test_mesh_is_outward_closed_boxes_and_follows_the_pose():
    mesh = gripper_mesh(CFG, 0.05)
    finger = 0.01 * 0.02 * 0.045
    palm = 0.10 * 0.02 * 0.02
    # Divergence theorem: positive total = outward winding, equal to the boxes' volume.
    assert np.isclose(_signed_volume(mesh.vertices.astype(np.float64), mesh.triangles), 2 * finger + palm, rtol=1e-5)
    pose = np.asarray(se3.pose(se3.rotation_about_axis(jnp.array([1.0, 2.0, 3.0]), 0.7), jnp.array([0.1, -0.2, 0.6])))
    posed = gripper_mesh(CFG, 0.05, pose)
    np.testing.assert_allclose(posed.vertices, mesh.vertices @ pose[:3, :3].T + pose[:3, 3], atol=1e-6)
    o3d_mesh = to_open3d(posed)
    np.testing.assert_allclose(np.asarray(o3d_mesh.vertices), posed.vertices, atol=1e-6)
    assert np.asarray(o3d_mesh.triangles).shape == (36, 3)


def test_bad_inputs_raise_input_errors():
    with pytest.raises(InputError, match="max_opening"):
        GripperConfig(max_opening=-0.01)
    with pytest.raises(InputError, match="finger_samples"):
        GripperConfig(finger_samples=(1, 4, 4))
    with pytest.raises(InputError, match="width"):
        gripper_mesh(CFG, 0.2)
    with pytest.raises(InputError, match="4x4"):
        gripper_mesh(CFG, 0.05, np.eye(3))


def test_dimensions_are_traced_counts_static():
    traces = []

    @jax.jit
    def spread(config):
        traces.append(1)
        return gripper_points(config, 0.05)[:, 0].max()

    a = spread(GripperConfig())
    b = spread(GripperConfig(finger_thickness=0.02, palm_width=0.12))
    assert len(traces) == 1
    assert np.isclose(a, 0.05) and np.isclose(b, 0.06)
    spread(GripperConfig(finger_samples=(2, 2, 2)))
    assert len(traces) == 2


def test_presets_carry_the_published_stroke_and_force_and_load_by_name_or_file(tmp_path):
    robotiq, franka = GripperConfig.robotiq_2f85(), GripperConfig.franka_hand()
    assert robotiq.max_opening == 0.085 and 20.0 <= robotiq.grip_force <= 235.0
    assert franka.max_opening == 0.08 and franka.grip_force == 70.0
    for name, make in GRIPPERS.items():
        assert load_gripper(name) == make()
        # Each preset's solid: the fingers' inner faces at ±width/2, the palm behind them.
        boxes = gripper_boxes(make(), 0.05)
        np.testing.assert_allclose([boxes.hi[0, 0], boxes.lo[1, 0]], [-0.025, 0.025], atol=1e-7)
        assert float(boxes.hi[2, 2]) == pytest.approx(make().tip_extent - make().finger_length)
    assert GRIPPER_NAMES == tuple(GRIPPERS)  # the CLI's help spells the same names
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"max_opening": 0.11, "grip_force": 50, "finger_samples": [3, 4, 10]}))
    loaded = load_gripper(str(path))
    assert (loaded.max_opening, loaded.grip_force, loaded.finger_samples) == (0.11, 50, (3, 4, 10))
    assert loaded.palm_width == pytest.approx(0.11 + 2 * loaded.finger_thickness)
    with pytest.raises(InputError, match="unknown gripper 'robotiq'"):
        load_gripper("robotiq")
    with pytest.raises(InputError, match="cannot read the gripper file"):
        load_gripper(str(tmp_path / "missing.json"))
    path.write_text(json.dumps({"max_openning": 0.1}))
    with pytest.raises(InputError, match="max_openning"):
        load_gripper(str(path))
    path.write_text(json.dumps({"grip_force": -3}))
    with pytest.raises(InputError, match="grip_force must be > 0"):
        load_gripper(str(path))


def test_cli_gripper_flag_names_what_is_wrong():
    parser = argparse.ArgumentParser()
    add_gripper_option(parser)
    assert gripper_from(parser.parse_args([])) == GripperConfig()
    assert gripper_from(parser.parse_args(["--gripper", "franka_hand"])) == GripperConfig.franka_hand()
    with pytest.raises(InputError, match="--gripper: unknown gripper 'hand'"):
        gripper_from(parser.parse_args(["--gripper", "hand"]))
