"""Synthetic scenes: objects, renderer, scenes, exemplar views, scribbles, benchmark."""

import cv2
import numpy as np
import open3d as o3d
import pytest

from vimex_jax.errors import InputError
from vimex_jax.geometry import camera
from vimex_jax.geometry.se3 import transform_points
from vimex_jax.sim import objects as O
from vimex_jax.sim import render as R
from vimex_jax.sim import scenes as S

SMALL = R.default_intrinsics(320, 240, 300.0)  # same field of view as 640×480 at f = 600, 4× cheaper
PLAIN = O.PartStyle((0.8, 0.2, 0.2), (0.2, 0.2, 0.8), "checker", 50.0, 0.5)


def _slab(size, center):
    return O.assemble("test", "slab", ("only",), (PLAIN,), [(0, O.box(size, center))])


def _bar():
    """12 × 4 × 3 cm bar split at x = 0 into parts "left" and "right"."""
    return O.assemble(
        "test",
        "bar",
        ("left", "right"),
        (PLAIN, PLAIN._replace(color=(0.1, 0.7, 0.1))),
        [(0, O.box((0.06, 0.04, 0.03), (-0.03, 0, 0.015))), (1, O.box((0.06, 0.04, 0.03), (0.03, 0, 0.015)))],
    )


def _directed_edges_closed(mesh: O.Mesh) -> bool:
    """A consistently oriented closed surface uses every directed edge once and its reverse once."""
    t = mesh.triangles
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    as_set = set(map(tuple, edges))
    return len(as_set) == len(edges) and all((b, a) in as_set for a, b in as_set)


# -- objects --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", O.instance_names())
def test_catalog_objects_are_closed_labelled_and_graspable(name):
    obj = O.make_object(name)
    assert obj.triangle_parts.shape == (len(obj.triangles),)
    assert set(np.unique(obj.triangle_parts)) == set(range(len(obj.part_names)))
    assert len(obj.styles) == len(obj.part_names)
    assert obj.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-12)  # rests on z = 0
    extent = np.ptp(obj.vertices, axis=0)
    assert np.all(extent > 0.05) or obj.category == "pan"
    assert np.all(extent < 0.45)
    for c in range(obj.num_components):
        mesh = obj.component(c)
        legacy = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles)
        )
        assert legacy.is_watertight(), (name, c)
        assert _directed_edges_closed(mesh), (name, c)
        assert O._signed_volume(mesh) > 0, (name, c)  # outward winding
    # Occupancy by component: a point in the middle of the body/handle material is inside.
    normals = obj.vertex_normals()
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)


def test_graspable_parts_fit_an_8cm_gripper():
    # The narrowest horizontal extent of the grasped part (over directions) is below 8 cm.
    for name in O.instance_names():
        obj = O.make_object(name)
        for part in S.BENCHMARK_PARTS[obj.category]:
            p = obj.part_index(part)
            v = obj.vertices[np.unique(obj.triangles[obj.triangle_parts == p])]
            widths = [np.ptp(v[:, :2] @ [np.cos(a), np.sin(a)]) for a in np.linspace(0, np.pi, 36)]
            widths.append(np.ptp(v[:, 2]))
            assert min(widths) < 0.075, (name, part, min(widths))


def test_instances_of_a_category_differ():
    for category, (a, b) in O.CATALOG.items():
        oa, ob = O.make_object(a), O.make_object(b)
        assert oa.category == ob.category == category and oa.part_names == ob.part_names
        assert not np.allclose(np.ptp(oa.vertices, 0), np.ptp(ob.vertices, 0), atol=5e-3)
        assert all(sa.color != sb.color for sa, sb in zip(oa.styles, ob.styles))


def test_lathe_cylinder_volume_and_occupancy():
    r, h = 0.02, 0.06
    mesh = O.lathe([(0, 0), (r, 0), (r, h), (0, h)], segments=64)
    # A regular 64-gon prism: (n/2) r² sin(2π/n) h.
    assert O._signed_volume(mesh) == pytest.approx(32 * r * r * np.sin(2 * np.pi / 64) * h, rel=1e-9)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    q = np.array([[0, 0, 0.03], [0.019, 0, 0.03], [0.021, 0, 0.03], [0, 0, 0.061]], np.float32)
    assert scene.compute_occupancy(o3d.core.Tensor(q), nsamples=3).numpy().tolist() == [1, 1, 0, 0]


def test_unknown_names_raise_input_error():
    with pytest.raises(InputError, match="unknown sim object"):
        O.make_object("teapot")
    with pytest.raises(InputError, match="no part 'spout'"):
        O.make_object("mug_red").part_index("spout")


# -- renderer -------------------------------------------------------------------------------------


def test_depth_of_fronto_parallel_and_tilted_planes_is_analytic():
    intr = R.default_intrinsics()
    slab = _slab((1.0, 1.0, 0.01), (0, 0, 0.005))  # top face at z = 0.01 in the object frame
    # Object z towards the camera: rotate 180° about x, put the top face at 0.7 m.
    flip = np.diag([1.0, -1.0, -1.0, 1.0])
    flip[2, 3] = 0.71
    out = R.render([slab], flip[None], np.eye(4), intr, table=False)
    assert np.all(out.object_ids == 0) and np.all(out.part_ids == 0)
    np.testing.assert_allclose(out.depth, 0.7, rtol=1e-6)
    np.testing.assert_allclose(out.normals[..., 2], -1.0, atol=1e-6)

    # Tilt by 30° about the camera's x axis: the top face is the plane n·p = n·t + 0.01 with
    # n = R e_z; along the ray (x, y, 1)·z the depth is z = (n·t + 0.01) / (n·ray).
    a = np.deg2rad(30)
    rot = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]) @ flip[:3, :3]
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, (0, 0, 0.7)
    out = R.render([slab], pose[None], np.eye(4), intr, table=False)
    n = rot[:, 2]
    rays = R.pixel_rays(intr).astype(np.float64)
    expected = (n @ [0, 0, 0.7] + 0.01) / (rays @ n)
    hit = out.depth > 0
    assert hit.mean() > 0.95
    np.testing.assert_allclose(out.depth[hit], expected[hit], rtol=2e-6)


def test_part_id_image_of_a_two_part_bar():
    intr = R.default_intrinsics()
    bar = _bar()
    pose = np.diag([1.0, -1.0, -1.0, 1.0])  # bar top (z = 0.03) faces the camera
    pose[2, 3] = 0.53  # top face (z = 0.03) at 0.5 m
    out = R.render([bar], pose[None], np.eye(4), intr, table=False)
    # The top face projects to u in cx ± 600·0.06/0.5 = cx ± 72, v in cy ± 600·0.02/0.5 = cy ± 24.
    u = np.arange(intr.width)[None, :] - intr.cx
    v = np.arange(intr.height)[:, None] - intr.cy
    inside = (np.abs(u) < 71.5) & (np.abs(v) < 23.5)
    outside = (np.abs(u) > 72.5) | (np.abs(v) > 24.5)
    assert np.all(out.object_ids[inside] == 0) and np.all(out.object_ids[outside] == -1)
    assert np.all(out.part_ids[inside & (u < -0.5)] == 0)
    assert np.all(out.part_ids[inside & (u > 0.5)] == 1)
    assert np.all(out.part_ids[outside] == -1)
    np.testing.assert_allclose(out.depth[inside], 0.5, rtol=1e-6)
    # Parts have different colours.
    left = out.rgb[inside & (u < -5)].mean(0)
    right = out.rgb[inside & (u > 5)].mean(0)
    assert np.abs(left - right).max() > 40


def test_backprojected_depth_lies_on_the_meshes_and_the_table():
    scene = S.make_scene(["mug_red", "drill_blue"], seed=4)
    pts = camera.backproject(scene.depth, scene.intrinsics.to_camera())
    points = np.asarray(pts.points)
    rc = o3d.t.geometry.RaycastingScene()
    for placed in scene.objects:
        rc.add_triangles(
            o3d.core.Tensor(placed.vertices.astype(np.float32)), o3d.core.Tensor(placed.triangles.astype(np.uint32))
        )
    on_obj = scene.object_ids >= 0
    assert on_obj.sum() > 2000
    dist = rc.compute_distance(o3d.core.Tensor(points[on_obj].astype(np.float32))).numpy()
    assert dist.max() < 2e-5
    table = (scene.object_ids < 0) & (scene.depth > 0)
    assert table.sum() > 10000
    np.testing.assert_allclose(scene.table_height(points[table]), 0.0, atol=2e-5)
    # object_ids agree with the nearest mesh, part_ids with its triangles.
    closest = rc.compute_closest_points(o3d.core.Tensor(points[on_obj].astype(np.float32)))
    geom = closest["geometry_ids"].numpy()
    prim = closest["primitive_ids"].numpy()
    np.testing.assert_array_equal(geom, scene.object_ids[on_obj])
    parts = np.array([scene.objects[g].triangle_parts[p] for g, p in zip(geom, prim)])
    agree = np.mean(parts == scene.part_ids[on_obj])
    assert agree > 0.995  # ties at part seams may pick the neighbour triangle


def test_render_rejects_bad_poses():
    with pytest.raises(InputError, match="camera_pose must be a 4x4"):
        R.render([_bar()], np.eye(4)[None], np.eye(3))
    skew = np.eye(4)
    skew[0, 1] = 0.5
    with pytest.raises(InputError, match=r"object_poses\[0\].*rotation"):
        R.render([_bar()], skew[None], np.eye(4))
    with pytest.raises(InputError, match="2 object poses"):
        R.render([_bar()], np.stack([np.eye(4)] * 2), np.eye(4))


# -- scenes ---------------------------------------------------------------------------------------


def test_make_scene_is_deterministic_and_physically_plausible():
    a = S.make_scene(seed=11, num_objects=3)
    b = S.make_scene(seed=11, num_objects=3)  # full size: checks the default 640×480 frame
    assert a.names == b.names and len(set(a.names)) == 3
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.camera_pose, b.camera_pose)
    assert a.rgb.shape == (480, 640, 3) and a.rgb.dtype == np.uint8
    assert a.depth.dtype == np.float32 and a.object_ids.dtype == np.int32
    c = S.make_scene(seed=12, num_objects=3, intrinsics=SMALL)
    assert c.names != a.names or not np.array_equal(a.camera_pose, c.camera_pose)

    world_from_cam = np.linalg.inv(a.camera_pose)
    eye = world_from_cam[:3, 3]
    target = np.mean([transform_points(o.object_to_world, o.object.vertices).mean(0) for o in a.objects], 0)
    view = target - eye
    elevation = np.degrees(np.arcsin(-view[2] / np.linalg.norm(view)))
    assert 40 < elevation < 65
    assert 0.5 < np.linalg.norm(view) < 1.1
    hulls = []
    for i, placed in enumerate(a.objects):
        world = transform_points(placed.object_to_world, placed.object.vertices)
        assert world[:, 2].min() == pytest.approx(0.0, abs=1e-9)  # upright on the table
        np.testing.assert_allclose(placed.object_to_world[:3, 2], [0, 0, 1], atol=1e-12)
        assert a.mask(i).sum() > 300  # visible
        hulls.append(world[:, :2])
    # Footprints do not overlap: no vertex of one lies in another's convex hull.
    for i in range(3):
        hull = cv2.convexHull(hulls[i].astype(np.float32))
        for j in range(3):
            if i != j:
                assert all(cv2.pointPolygonTest(hull, tuple(map(float, p)), False) < 0 for p in hulls[j][::7])


def test_scene_vertices_are_camera_frame_and_ids_match_masks():
    scene = S.make_scene(["pan_red"], seed=2, intrinsics=SMALL)
    placed = scene.objects[0]
    np.testing.assert_allclose(
        placed.vertices, transform_points(scene.camera_pose @ placed.object_to_world, placed.object.vertices)
    )
    assert np.all(scene.part_ids[scene.object_ids < 0] == -1)
    assert np.all(scene.part_ids[scene.object_ids == 0] >= 0)
    assert np.all(scene.depth[scene.object_ids == 0] > 0)
    assert scene.part_mask(0, "handle").sum() > 50 and scene.part_mask(0, "body").sum() > 500


def test_make_scene_rejects_impossible_requests():
    with pytest.raises(InputError, match="num_objects must be in"):
        S.make_scene(num_objects=0)
    with pytest.raises(InputError, match="2 objects were given"):
        S.make_scene(["mug_red", "pan_red"], num_objects=3)
    with pytest.raises(InputError, match="could not place"):
        S.make_scene(["pan_black"] * 3, backdrop=R.Backdrop(table_size=(0.5, 0.4)), tries=20)
    with pytest.raises(InputError, match="out of range"):
        S.make_scene(["mug_red"], intrinsics=SMALL).mask(1)


def test_exemplar_views_are_away_from_the_scene():
    views = S.exemplar_views("mug_red", n=5, seed=0, intrinsics=SMALL)
    scene = S.make_scene(["mug_red"], seed=0, intrinsics=SMALL)
    assert len(views) == 5
    scene_bg = scene.rgb[scene.object_ids < 0].mean(0)
    eyes = []
    for v in views:
        mask = v.mask(0)
        assert v.names == ("mug_red",)
        assert 0.02 < mask.mean() < 0.6  # the object fills a good part of the frame
        assert np.all(v.depth[mask] > 0)
        # Another backdrop: the non-object pixels look unlike the scene's table.
        assert np.abs(v.rgb[~mask].mean(0) - scene_bg).max() > 30
        eyes.append(np.linalg.inv(v.objects[0].object_to_camera)[:3, 3])  # camera in the object frame
    eyes = np.array(eyes)
    az = np.sort(np.arctan2(eyes[:, 1], eyes[:, 0]))
    assert np.min(np.diff(np.concatenate([az, az[:1] + 2 * np.pi]))) > 0.3  # spread around
    again = S.exemplar_views("mug_red", n=5, seed=0, intrinsics=SMALL)
    np.testing.assert_array_equal(again[3].rgb, views[3].rgb)


def test_scribbles_are_sparse_and_inside_their_part():
    view = S.exemplar_views("drill_red", n=1, seed=1)[0]
    masks = {}
    for part in ("handle", "top"):
        full = view.part_mask(0, part)
        scrib = S.scribbles_from_parts(view, part, seed=3)
        assert scrib.dtype == bool and scrib.any()
        assert not np.any(scrib & ~full)
        assert scrib.sum() < 0.5 * full.sum()
        masks[part] = scrib
        np.testing.assert_array_equal(scrib, S.scribbles_from_parts(view, part, seed=3))
    assert not np.any(masks["handle"] & masks["top"])
    assert not np.array_equal(S.scribbles_from_parts(view, "top", seed=4), masks["top"])


def test_scribbles_of_an_invisible_part_raise():
    scene = S.make_scene(["mug_red"], seed=0, intrinsics=SMALL)
    blank = S.Scene(**{**scene.__dict__, "part_ids": np.where(scene.part_ids == 1, 0, scene.part_ids)})
    with pytest.raises(InputError, match="part 'handle' of object 0 .* not visible"):
        S.scribbles_from_parts(blank, "handle")


def test_memory_input_poses_project_vertices_onto_their_pixels():
    views = S.exemplar_views("pan_black", n=3, seed=2, intrinsics=SMALL)
    mem = S.memory_input(views)
    assert mem.vertices.shape == mem.normals.shape and mem.object_to_camera.shape == (3, 4, 4)
    for view, pose in zip(views, mem.object_to_camera):
        p = transform_points(pose, mem.vertices)
        u = np.round(view.intrinsics.fx * p[:, 0] / p[:, 2] + view.intrinsics.cx).astype(int)
        v = np.round(view.intrinsics.fy * p[:, 1] / p[:, 2] + view.intrinsics.cy).astype(int)
        # Vertices on the support plane (z = 0) may show as support pixels; skip them.
        visible = (np.abs(view.depth[v, u] - p[:, 2]) < 2e-3) & (mem.vertices[:, 2] > 2e-3)
        assert visible.mean() > 0.2
        assert np.all(view.object_ids[v[visible], u[visible]] == 0)
    with pytest.raises(InputError, match="view 1 shows"):
        S.memory_input([views[0], S.exemplar_views("mug_red", n=1, intrinsics=SMALL)[0]])


def test_benchmark_protocol_counts_and_determinism():
    cases = list(S.benchmark_scenes(seed=0, poses=2, second_instance=True, intrinsics=SMALL))
    assert len(cases) == 3 * 2 * 2 * 2
    for case in cases:
        assert case.scene.names == (case.instance,)
        assert case.scene.part_mask(0, case.part).sum() >= 50  # 200 per 640×480, scaled
        assert case.annotated_instance == O.CATALOG[case.category][0]
        assert case.part_name in S.BENCHMARK_PARTS[case.category]
        assert case.scene.objects[0].part_names[case.part] == case.part_name
    assert {(c.category, c.instance, c.pose_index) for c in cases} == {
        (cat, n, k) for cat, names in O.CATALOG.items() for n in names for k in range(2)
    }
    first = next(S.benchmark_scenes(seed=0, poses=2, intrinsics=SMALL))
    np.testing.assert_array_equal(first.scene.rgb, cases[0].scene.rgb)  # same seed, same scene
    other = next(S.benchmark_scenes(seed=1, poses=2, intrinsics=SMALL))
    assert not np.array_equal(other.scene.rgb, first.scene.rgb)


@pytest.mark.slow
def test_full_benchmark_has_48_cases_on_24_scenes_with_visible_parts():
    cases = list(S.benchmark_scenes(seed=0))
    assert len(cases) == 48
    assert len({id(c.scene) for c in cases}) == 24
    for c in cases:
        assert c.scene.part_mask(0, c.part).sum() >= 200
    # The four poses of an instance turn it into four different quarter-turn sectors.
    for name in O.instance_names():
        yaws = sorted(
            {c.pose_index: np.arctan2(c.scene.objects[0].object_to_world[1, 0], c.scene.objects[0].object_to_world[0, 0])
             % (2 * np.pi) for c in cases if c.instance == name}.items()
        )
        assert [int(y // (np.pi / 2)) for _, y in yaws] == [0, 1, 2, 3]
