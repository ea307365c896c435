"""Intrinsics, depth loading, back-projection, normals, object boxes, SE(3) helpers."""

import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
import pytest

from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.features import preprocess
from vimex_jax.geometry import camera, se3

FX, FY, CX, CY, W, H = 50.0, 55.0, 15.5, 11.0, 32, 24


def _intr():
    return camera.intrinsics_from(fx=FX, fy=FY, cx=CX, cy=CY, width=W, height=H)


def _same(a, b):
    assert (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose([a.fx, a.fy, a.cx, a.cy], [b.fx, b.fy, b.cx, b.cy], rtol=1e-6)


# -- intrinsics ---------------------------------------------------------------------------------


def test_intrinsics_from_every_source(tmp_path):
    ref = _intr()
    K = [[FX, 0, CX], [0, FY, CY], [0, 0, 1]]
    _same(camera.intrinsics_from(np.array(K), width=W, height=H), ref)
    _same(camera.intrinsics_from({"K": sum(K, []), "width": W, "height": H}), ref)
    _same(camera.intrinsics_from({"k": sum(K, []), "width": W, "height": H}), ref)
    _same(camera.intrinsics_from(o3d.camera.PinholeCameraIntrinsic(W, H, FX, FY, CX, CY)), ref)
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"fx": FX, "fy": FY, "cx": CX, "cy": CY, "width": W, "height": H}))
    _same(camera.intrinsics_from(path), ref)
    # Open3D writes its JSON column-major; reading it back must not transpose K.
    o3d_path = tmp_path / "o3d.json"
    o3d.io.write_pinhole_camera_intrinsic(str(o3d_path), o3d.camera.PinholeCameraIntrinsic(W, H, FX, FY, CX, CY))
    _same(camera.intrinsics_from(str(o3d_path)), ref)
    np.testing.assert_allclose(camera.intrinsics_matrix(ref), K)


def test_intrinsics_is_a_pytree_with_static_size():
    intr = _intr()
    leaves = jax.tree_util.tree_leaves(intr)
    assert len(leaves) == 4
    out = jax.jit(lambda i: i.fx * i.width)(intr)
    assert float(out) == pytest.approx(FX * W)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(source=np.eye(4), width=W, height=H), "3x3"),
        (dict(source=[[-1, 0, 1], [0, 1, 1], [0, 0, 1]], width=W, height=H), "focal lengths must be positive"),
        (dict(source=[[1, 0, 1], [0, 1, 1], [0, 0, 1]]), "width and height"),
        (dict(source={"K": [1, 0, 1, 0, 1, 1, 0, 0, 1], "width": 0, "height": 5}), "positive integers"),
        (dict(source={"f": 1}), "expected keys"),
        (dict(fx=1.0, fy=0.0, cx=0.0, cy=0.0, width=2, height=2), "focal lengths"),
    ],
)
def test_intrinsics_errors(kwargs, match):
    source = kwargs.pop("source", None)
    with pytest.raises(InputError, match=match):
        camera.intrinsics_from(source, **kwargs)


def test_intrinsics_file_errors(tmp_path):
    with pytest.raises(FileFormatError, match="does not exist"):
        camera.intrinsics_from(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(FileFormatError, match="bad.json"):
        camera.intrinsics_from(bad)


def test_check_image_size():
    intr = _intr()
    camera.check_image_size(intr, np.zeros((H, W, 3)))
    with pytest.raises(InputError, match=r"32x24"):
        camera.check_image_size(intr, np.zeros((W, H)), "depth")


# -- depth --------------------------------------------------------------------------------------


def test_load_depth_png_millimetres_and_missing(tmp_path):
    mm = np.array([[0, 1000, 1500], [65535, 250, 0]], np.uint16)
    path = tmp_path / "d.png"
    cv2.imwrite(str(path), mm)
    d = camera.load_depth(path)
    assert d.dtype == np.float32
    np.testing.assert_allclose(d, [[np.nan, 1.0, 1.5], [65.535, 0.25, np.nan]], rtol=1e-6)
    d4 = camera.load_depth(path, scale=0.0001)
    np.testing.assert_allclose(d4[0, 1], 0.1, rtol=1e-6)


def test_load_depth_arrays_and_npy(tmp_path):
    arr = np.array([[0.0, np.nan, 0.7], [-1.0, np.inf, 2.0]], np.float32)
    expect = [[np.nan, np.nan, 0.7], [np.nan, np.nan, 2.0]]
    np.testing.assert_allclose(camera.load_depth(arr), expect)
    np.save(tmp_path / "d.npy", arr)
    np.testing.assert_allclose(camera.load_depth(tmp_path / "d.npy"), expect)
    with pytest.raises(InputError, match="single-channel"):
        camera.load_depth(np.zeros((4, 4, 3)))
    with pytest.raises(InputError, match="scale"):
        camera.load_depth(arr, scale=0)
    (tmp_path / "junk.png").write_bytes(b"not a png")
    with pytest.raises(FileFormatError, match="junk.png"):
        camera.load_depth(tmp_path / "junk.png")
    with pytest.raises(FileFormatError, match="does not exist"):
        camera.load_depth(tmp_path / "nope.png")


# -- back-projection and normals ----------------------------------------------------------------


def test_backproject_matches_open3d_and_roundtrips():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 2.0, (H, W)).astype(np.float32)
    depth[3, 4] = 0.0
    depth[5, 6] = np.nan
    mask = np.ones((H, W), bool)
    mask[0, :] = False
    pim = camera.backproject(jnp.asarray(depth), _intr(), jnp.asarray(mask))
    valid = np.isfinite(depth) & (depth > 0) & mask
    np.testing.assert_array_equal(pim.valid, valid)
    o3d_depth = np.where(valid, depth, 0).astype(np.float32)
    pc = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(o3d_depth),
        o3d.camera.PinholeCameraIntrinsic(W, H, FX, FY, CX, CY),
        depth_scale=1.0,
        depth_trunc=100.0,
    )
    np.testing.assert_allclose(np.asarray(pim.points)[valid], np.asarray(pc.points), atol=1e-5)
    assert np.all(np.asarray(pim.points)[~valid] == 0)
    uv, z = camera.project(_intr(), pim.points)
    rows, cols = np.nonzero(valid)
    np.testing.assert_allclose(np.asarray(uv)[valid], np.stack([cols, rows], 1), atol=1e-4)
    np.testing.assert_allclose(np.asarray(z)[valid], depth[valid], rtol=1e-6)


def test_normals_of_tilted_plane():
    # Plane z = 1 + 0.3 x: along the ray (xn, yn, 1) the depth is 1 / (1 - 0.3 xn).
    intr = _intr()
    v, u = np.mgrid[0:H, 0:W]
    xn = (u - CX) / FX
    depth = (1.0 / (1.0 - 0.3 * xn)).astype(np.float32)
    depth[10, 10] = np.nan
    n, ok = jax.jit(lambda d: camera.depth_normals(camera.backproject(d, intr)))(jnp.asarray(depth))
    n, ok = np.asarray(n), np.asarray(ok)
    expect = np.array([0.3, 0.0, -1.0]) / np.sqrt(1.09)  # towards the camera: n · P < 0
    interior = np.zeros((H, W), bool)
    interior[1:-1, 1:-1] = True
    hole = np.zeros((H, W), bool)
    hole[10, 9:12] = hole[9:12, 10] = True
    np.testing.assert_array_equal(ok, interior & ~hole)
    np.testing.assert_allclose(n[ok], np.broadcast_to(expect, n[ok].shape), atol=1e-4)
    assert np.all(n[~ok] == 0)


def test_object_box_margins_and_empty():
    intr = _intr()
    depth = np.full((H, W), np.nan, np.float32)
    depth[int(CY), int(CX) + 5] = 1.0  # x = 5 / FX - 0.5 / FX at z = 1
    depth[int(CY) + 4, int(CX) - 5] = 2.0
    pim = camera.backproject(jnp.asarray(depth), intr)
    box = camera.object_box(pim, depth_margin=0.3, margin=0.01)
    x = [(int(CX) + 5 - CX) / FX * 1.0, (int(CX) - 5 - CX) / FX * 2.0]
    y = [(int(CY) - CY) / FY * 1.0, (int(CY) + 4 - CY) / FY * 2.0]
    np.testing.assert_allclose(box.lo, [min(x) - 0.01, min(y) - 0.01, 1.0 - 0.01], rtol=1e-5)
    np.testing.assert_allclose(box.hi, [max(x) + 0.01, max(y) + 0.01, 2.0 + 0.01 + 0.3], rtol=1e-5)
    assert bool(box.nonempty)
    empty = camera.object_box(camera.backproject(jnp.zeros((H, W)), intr), 0.3, 0.01)
    assert not bool(empty.nonempty)
    assert np.all(np.isfinite(empty.lo)) and np.all(np.asarray(empty.hi) > np.asarray(empty.lo))


# -- patch-grid sampling ------------------------------------------------------------------------


def test_sample_grid_bilinear_and_clamped():
    rng = np.random.default_rng(1)
    vals = rng.normal(size=(3, 4, 2)).astype(np.float32)
    xy = np.array([[1.25, 0.5], [0.0, 0.0], [-3.0, 9.0], [3.0, 2.0]], np.float32)
    out = np.asarray(camera.sample_grid(jnp.asarray(vals), jnp.asarray(xy)))
    by_hand = 0.5 * (0.75 * vals[0, 1] + 0.25 * vals[0, 2]) + 0.5 * (0.75 * vals[1, 1] + 0.25 * vals[1, 2])
    np.testing.assert_allclose(out[0], by_hand, rtol=1e-5)
    np.testing.assert_allclose(out[1], vals[0, 0], rtol=1e-6)
    np.testing.assert_allclose(out[2], vals[2, 0], rtol=1e-6)
    np.testing.assert_allclose(out[3], vals[2, 3], rtol=1e-6)


def test_pixel_to_grid_follows_the_crop_transform():
    # Crop offset (4, 2), 2 crop pixels per image pixel, 8-pixel patches with stride 8: image
    # pixel (col 7, row 5) has centre (7.5, 5.5) → crop (7, 7) → grid ((7-4)/8, (7-4)/8).
    t = preprocess.CropTransform(jnp.array([4.0, 2.0]), jnp.array(2.0), jnp.array(True))
    g = camera.pixel_to_grid(t, jnp.array([7.0, 5.0]), patch_size=8, stride=8)
    np.testing.assert_allclose(g, [3 / 8, 3 / 8])


# -- SE(3) --------------------------------------------------------------------------------------


def _rodrigues(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


def test_se3_helpers_against_numpy():
    R = _rodrigues([1.0, 2.0, -0.5], 0.7)
    np.testing.assert_allclose(se3.rotation_about_axis(jnp.array([2.0, 4.0, -1.0]), 0.7), R, atol=1e-6)
    t = np.array([0.1, -0.2, 0.3])
    T = np.asarray(se3.pose(jnp.asarray(R), jnp.asarray(t)))
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-6)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-6)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    pts = np.random.default_rng(2).normal(size=(5, 7, 3))
    np.testing.assert_allclose(se3.transform_points(jnp.asarray(T), jnp.asarray(pts)), pts @ R.T + t, atol=1e-5)
    np.testing.assert_allclose(se3.inverse(jnp.asarray(T)) @ T, np.eye(4), atol=1e-5)
    np.testing.assert_allclose(se3.camera_center(jnp.asarray(T)), -R.T @ t, atol=1e-6)


def test_look_at_opencv_frame():
    eye, target = np.array([0.5, -0.8, 0.6]), np.array([0.0, 0.1, 0.05])
    cam_to_world = np.asarray(se3.look_at(jnp.asarray(eye), jnp.asarray(target)))
    w2c = np.asarray(se3.inverse(jnp.asarray(cam_to_world)))
    np.testing.assert_allclose(cam_to_world[:3, :3] @ cam_to_world[:3, :3].T, np.eye(3), atol=1e-5)
    assert np.linalg.det(cam_to_world[:3, :3]) == pytest.approx(1.0, abs=1e-5)
    t_cam = w2c[:3, :3] @ target + w2c[:3, 3]
    np.testing.assert_allclose(t_cam[:2], [0, 0], atol=1e-5)  # on the optical axis
    assert t_cam[2] == pytest.approx(np.linalg.norm(target - eye), rel=1e-5)
    up_cam = w2c[:3, :3] @ np.array([0, 0, 1.0])
    assert up_cam[1] < 0 and abs(up_cam[0]) < 1e-5  # world up is image up (−y), no roll
    np.testing.assert_allclose(se3.camera_center(jnp.asarray(w2c)), eye, atol=1e-5)
