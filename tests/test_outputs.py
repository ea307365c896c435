"""Grasp files (JSON, graspnetAPI rows, .ply) and the pictures, against hand-computed answers."""

import json
import math

import numpy as np
import open3d as o3d
import pytest

from vimex_jax import outputs, visualize
from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.grasp.gripper import GripperConfig

GRIPPER = GripperConfig()
INTR = {"fx": 100.0, "fy": 100.0, "cx": 50.0, "cy": 40.0, "width": 100, "height": 80}


def rotation(axis, angle):
    a = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def pose(rot, t):
    p = np.eye(4)
    p[:3, :3] = rot
    p[:3, 3] = t
    return p


def test_graspnet_row_of_the_identity_pose_is_hand_computed():
    row = outputs.to_graspnet(np.eye(4)[None], [0.04], [0.5], [3], GRIPPER)[0]
    assert row.shape == (17,)
    assert row[0] == 0.5 and row[1] == 0.04
    assert row[2] == GRIPPER.finger_width and row[3] == GRIPPER.tip_extent
    # graspnet x (approach) = our z, y (closing) = our x, z = our y: columns e_z, e_x, e_y.
    np.testing.assert_array_equal(row[4:13], [0, 1, 0, 0, 0, 1, 1, 0, 0])
    np.testing.assert_array_equal(row[13:16], [0, 0, 0])
    assert row[16] == 3


def test_graspnet_round_trip_and_finger_geometry_on_a_known_pose():
    p = pose(rotation([1, 2, -0.5], 0.9), [0.1, -0.05, 0.6])
    width = 0.05
    row = outputs.to_graspnet(p[None], [width], [0.2], [1], GRIPPER)
    back = outputs.from_graspnet(row)
    np.testing.assert_allclose(back.poses[0], p, atol=1e-12)
    assert back.widths[0] == width and back.scores[0] == 0.2 and back.object_ids[0] == 1

    # The same physical fingertips in both conventions: ours at (±w/2, 0, tip_extent) in our
    # frame; graspnet's at (depth, ±w/2, 0) in theirs (plot_gripper_pro_max).
    r_gn, t_gn, depth = row[0, 4:13].reshape(3, 3), row[0, 13:16], row[0, 3]
    for s in (-1.0, 1.0):
        ours = p[:3, :3] @ np.array([s * width / 2, 0, GRIPPER.tip_extent]) + p[:3, 3]
        theirs = r_gn @ np.array([depth, s * width / 2, 0]) + t_gn
        np.testing.assert_allclose(theirs, ours, atol=1e-12)
    np.testing.assert_allclose(r_gn[:, 0], p[:3, 2])  # approach
    assert np.isclose(np.linalg.det(r_gn), 1.0)


def test_graspnet_refuses_bad_arrays():
    with pytest.raises(InputError, match=r"\(n, 17\)"):
        outputs.from_graspnet(np.zeros((2, 16)))
    bad = outputs.to_graspnet(np.eye(4)[None], [0.04], [1.0], [0])
    bad[0, 4] = 3.0
    with pytest.raises(InputError, match="orthonormal"):
        outputs.from_graspnet(bad)
    with pytest.raises(InputError, match="widths"):
        outputs.to_graspnet(np.tile(np.eye(4), (2, 1, 1)), [0.04, 0.05, 0.06], [1, 1], [0, 0])


def records():
    return [
        outputs.GraspRecord(pose(rotation([0, 0, 1], 0.3), [0.01, -0.02, 0.5]), 0.03, math.log(0.25), "handle",
                            "visible", "mug", 0),
        outputs.GraspRecord(pose(rotation([1, 0, 0], 2.0), [0.0, 0.0, 0.45]), 0.06, -math.inf, "body",
                            "occluded", "mug", 1),
    ]


def test_json_round_trip(tmp_path):
    recs = records()
    path = outputs.write_grasps_json(tmp_path / "g.json", recs, {"scene": "s0"})
    doc = json.loads(path.read_text())
    assert doc["scene"] == "s0" and doc["format"] == "vimex-grasps"
    assert doc["grasps"][0]["score"] == pytest.approx(0.25)
    assert doc["grasps"][1]["log_weight"] is None and doc["grasps"][1]["score"] == 0.0
    back = outputs.read_grasps_json(path)
    for a, b in zip(recs, back):
        np.testing.assert_array_equal(a.pose, b.pose)
        assert (a.width, a.part, a.routine, a.object, a.detection) == (b.width, b.part, b.routine, b.object, b.detection)
        assert a.log_weight == b.log_weight
    arr = outputs.records_to_graspnet(back)
    assert arr.shape == (2, 17)
    np.testing.assert_allclose(arr[:, 0], [0.25, 0.0])
    np.testing.assert_array_equal(arr[:, 16], [0, 1])


def test_json_errors_name_the_file(tmp_path):
    with pytest.raises(FileFormatError, match="no such grasp file"):
        outputs.read_grasps_json(tmp_path / "missing.json")
    (tmp_path / "other.json").write_text('{"format": "something"}')
    with pytest.raises(FileFormatError, match="other.json: not a vimex-grasps file"):
        outputs.read_grasps_json(tmp_path / "other.json")
    (tmp_path / "cut.json").write_text('{"format": "vimex-grasps", "version": 1, "grasps": [{"pose": [[1]]}]}')
    with pytest.raises(FileFormatError, match="grasp 0 is incomplete"):
        outputs.read_grasps_json(tmp_path / "cut.json")


def test_graspnet_npy_loads_back(tmp_path):
    arr = outputs.records_to_graspnet(records())
    path = outputs.write_graspnet_npy(tmp_path / "g.npy", arr)
    np.testing.assert_array_equal(np.load(path), arr)


def test_ply_holds_the_cloud_and_one_gripper_per_grasp(tmp_path):
    depth = np.full((80, 100), 0.5, np.float32)
    depth[:, :50] = 0  # missing on the left half
    rgb = np.zeros((80, 100, 3), np.uint8)
    rgb[..., 1] = 200
    recs = records()
    path = outputs.write_scene_ply(tmp_path / "s.ply", rgb, depth, INTR, recs, GRIPPER, stride=10)
    mesh = o3d.io.read_triangle_mesh(str(path))
    verts = np.asarray(mesh.vertices)
    n_points = 8 * 5  # rows 0, 10, ..., 70 and columns 50, 60, ..., 90
    assert len(verts) == n_points + 24 * len(recs)
    assert len(mesh.triangles) == 36 * len(recs)
    # Pixel (row 0, col 50): ((50 - cx) z / fx, (0 - cy) z / fy, z).
    np.testing.assert_allclose(verts[0], [0.0, -0.2, 0.5], atol=1e-6)
    np.testing.assert_allclose(np.asarray(mesh.vertex_colors)[0], [0, 200 / 255, 0], atol=1e-2)
    from vimex_jax.grasp.gripper import gripper_mesh

    want = gripper_mesh(GRIPPER, recs[1].width, recs[1].pose).vertices
    np.testing.assert_allclose(verts[n_points + 24:], want, atol=1e-6)


def test_draw_grasps_marks_the_projected_centre():
    rgb = np.zeros((80, 100, 3), np.uint8)
    p = pose(np.eye(3), [0.01, -0.02, 0.5])  # projects to u = 100*0.01/0.5 + 50 = 52, v = 36
    out = visualize.draw_grasps(rgb, p[None], [0.04], INTR, GRIPPER, colours=[(255, 0, 255)])
    assert tuple(out[36, 52]) == (255, 0, 255)
    assert rgb.sum() == 0  # the input is left alone
    far = visualize.draw_grasps(rgb, pose(np.eye(3), [0, 0, -0.5])[None], [0.04], INTR, GRIPPER)
    assert far.sum() == 0  # behind the camera: nothing drawn


def test_gripper_segments_are_the_box_edges():
    seg = visualize.gripper_segments(GRIPPER, 0.04, np.eye(4))
    assert seg.shape == (36, 2, 3)
    lengths = np.sort(np.round(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1), 6))
    g = GRIPPER
    finger = [g.finger_thickness] * 4 + [g.finger_width] * 4 + [g.finger_length] * 4
    palm = [g.palm_width] * 4 + [g.palm_height] * 4 + [g.palm_depth] * 4
    np.testing.assert_allclose(lengths, np.sort(np.round(finger * 2 + palm, 6)), atol=1e-6)


def test_part_probability_image_reads_the_voxel_under_each_pixel():
    depth = np.full((80, 100), 0.5, np.float32)
    mask = np.zeros((80, 100), bool)
    mask[30:50, 40:60] = True
    origin = np.array([-0.1, -0.1, 0.45])
    size = np.array([0.02, 0.02, 0.02])
    prob = np.arange(10 * 10 * 5, dtype=np.float32).reshape(10, 10, 5) / 500
    img = visualize.part_probability_image(prob, origin, size, depth, INTR, mask)
    # Pixel (row 30, col 45): point ((45-50)*0.5/100, (30-40)*0.5/100, 0.5) = (-0.025, -0.05, 0.5)
    # -> voxel (floor(0.075/0.02), floor(0.05/0.02), floor(0.05/0.02)) = (3, 2, 2).
    assert img[30, 45] == pytest.approx(prob[3, 2, 2])
    assert np.isnan(img[10, 10]) and np.isnan(img[29, 45])
    assert np.isfinite(img[mask]).all()
    heat = visualize.part_heatmap(np.full((80, 100, 3), 200, np.uint8), img)
    assert not np.array_equal(heat[40, 50], heat[5, 95])


def test_detections_image_puts_neighbours_beside_the_scene():
    rgb = np.full((80, 100, 3), 120, np.uint8)
    mask = np.zeros((80, 100), bool)
    mask[20:60, 30:70] = True
    thumb = visualize.thumbnail(np.full((40, 30, 3), 250, np.uint8), size=32)
    assert thumb.shape == (32, 32, 3)
    out = visualize.detections_image(rgb, [mask], ["mug"], [[(thumb, "+0.30", True), (None, "-0.10", False)]], thumb=32)
    assert out.shape[0] == 80 and out.shape[1] > 100
    assert not np.array_equal(out[40, 50], rgb[40, 50])  # tinted inside the mask
    np.testing.assert_array_equal(out[75, 5], rgb[75, 5])  # untouched far outside
    with pytest.raises(InputError, match="1 masks but 2 labels"):
        visualize.detections_image(rgb, [mask], ["a", "b"])
