"""Memory records: antipodal distances on meshes with known answers, vertex descriptors, pooling."""

import jax.numpy as jnp
import numpy as np
import open3d as o3d
import pytest

from vimex_jax import memory
from vimex_jax.errors import InputError, MismatchError
from vimex_jax.features import preprocess
from vimex_jax.geometry import camera, se3
from vimex_jax.memory import Memory, PosedView


def _normals(mesh):
    mesh = o3d.geometry.TriangleMesh(mesh)
    mesh.compute_vertex_normals()
    return np.asarray(mesh.vertex_normals), np.asarray(mesh.vertices)


# -- antipodal distances ------------------------------------------------------------------------


def test_sphere_distance_is_the_diameter():
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=0.05, resolution=20)
    dist, escaped = memory.antipodal_distances(mesh)
    assert not escaped.any()
    # Facets sit slightly inside the sphere, so the chord is a hair under the diameter.
    np.testing.assert_allclose(dist, 0.1, rtol=3e-3)


def test_box_distances_are_the_side_lengths():
    sides = np.array([0.1, 0.2, 0.3])
    mesh = o3d.geometry.TriangleMesh.create_box(*sides).subdivide_midpoint(2)
    dist, escaped = memory.antipodal_distances(mesh)
    assert not escaped.any()
    n, _ = _normals(mesh)
    for axis in range(3):
        face = np.abs(n[:, axis]) > 0.999  # vertices inside a face, not on an edge
        assert face.sum() >= 6
        np.testing.assert_allclose(dist[face], sides[axis], rtol=1e-5)


def test_cylinder_side_and_caps():
    r, height, res = 0.04, 0.12, 15
    mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=r, height=height, resolution=res, split=4)
    dist, escaped = memory.antipodal_distances(mesh)
    assert not escaped.any()
    n, v = _normals(mesh)
    side = np.abs(n[:, 2]) < 1e-6
    caps = (np.abs(n[:, 2]) > 0.999) & (np.linalg.norm(v[:, :2], axis=1) < 1e-9)
    assert side.sum() > 10 and caps.sum() == 2
    # A side vertex sees the facet opposite it (odd resolution): r (1 + cos(π / res)) ≈ diameter.
    np.testing.assert_allclose(dist[side], r * (1 + np.cos(np.pi / res)), rtol=1e-5)
    np.testing.assert_allclose(dist[caps], height, rtol=1e-5)


def test_arrays_input_and_escaping_rays():
    mesh = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.1).subdivide_midpoint(1)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    np.testing.assert_allclose(memory.antipodal_distances((v, f))[0], memory.antipodal_distances(mesh)[0], rtol=1e-6)
    # Drop the z = 0.1 face: rays from the z = 0 face now leave the mesh.
    keep = ~np.all(v[f][:, :, 2] > 0.1 - 1e-9, axis=1)
    dist, escaped = memory.antipodal_distances((v, f[keep]))
    n, _ = _normals(o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f[keep])))
    bottom = (n[:, 2] < -0.999) & (v[:, 2] < 1e-9)
    assert bottom.sum() > 0 and escaped[bottom].all()
    np.testing.assert_array_equal(dist[escaped], 0.0)
    x_face = (np.abs(n[:, 0]) > 0.999) & (v[:, 2] < 0.1 - 1e-9)  # not on the open rim
    assert not escaped[x_face].any()


@pytest.mark.parametrize(
    "mesh, match",
    [
        ((np.zeros((3, 2)), np.array([[0, 1, 2]])), "vertices"),
        ((np.zeros((3, 3)), np.array([[0, 1, 3]])), "index vertices"),
        ((np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]])), "faces"),
        ("mesh.ply", "open3d TriangleMesh"),
    ],
)
def test_bad_meshes(mesh, match):
    with pytest.raises(InputError, match=match):
        memory.antipodal_distances(mesh)


# -- vertex descriptors -------------------------------------------------------------------------

W, H, F = 40, 30, 40.0
INTR = camera.intrinsics_from(fx=F, fy=F, cx=19.5, cy=14.5, width=W, height=H)
SPATIAL = np.stack([*np.meshgrid(np.arange(4.0), np.arange(3.0), indexing="xy"), np.ones((3, 4))], -1)  # (c, r, 1)


def _view(cam_z, crop_offset, scale, depth):
    t = preprocess.CropTransform(jnp.asarray(crop_offset, jnp.float32), jnp.asarray(scale, jnp.float32), jnp.array(True))
    w2c = se3.pose(jnp.eye(3), jnp.array([0.0, 0.0, -cam_z]))
    return PosedView(jnp.asarray(SPATIAL, jnp.float32), t, INTR, w2c, jnp.asarray(depth, jnp.float32))


def _grid_xy(p_world, cam_z, crop_offset, scale):
    z = p_world[:, 2] - cam_z
    u = F * p_world[:, 0] / z + 19.5
    v = F * p_world[:, 1] / z + 14.5
    crop = (np.stack([u, v], 1) + 0.5 - np.asarray(crop_offset)) * scale
    return (crop - 7.0) / 14.0


def test_vertex_descriptors_sample_where_they_project_from_the_nearest_seeing_view():
    rng = np.random.default_rng(0)
    verts = np.concatenate([
        np.stack([rng.uniform(-0.3, 0.3, 60), rng.uniform(-0.2, 0.2, 60), np.zeros(60)], 1),
        [[0.0, 0.0, -3.0]],  # behind both cameras
    ]).astype(np.float32)
    # View 0: camera at z = -1, the plane z = 0 at depth 1, but an occluder at depth 0.5 over
    # image columns < 12. View 1: farther (z = -2), sees the whole plane, another crop.
    d0 = np.ones((H, W), np.float32)
    d0[:, :12] = 0.5
    d1 = np.full((H, W), 2.0, np.float32)
    views = [_view(-1.0, (-2.0, -5.0), 1.4, d0), _view(-2.0, (1.0, 0.0), 1.2, d1)]
    out = memory.vertex_descriptors(verts, views, patch_size=14, stride=14)
    vis, view = np.asarray(out.visible), np.asarray(out.view)

    g0 = _grid_xy(verts, -1.0, (-2.0, -5.0), 1.4)
    g1 = _grid_xy(verts, -2.0, (1.0, 0.0), 1.2)
    col0 = np.round(F * verts[:, 0] / (verts[:, 2] + 1.0) + 19.5)
    in_crop = lambda g: (g[:, 0] >= -0.5) & (g[:, 0] <= 3.5) & (g[:, 1] >= -0.5) & (g[:, 1] <= 2.5)
    sees0 = (col0 >= 12) & in_crop(g0)
    sees1 = in_crop(g1)
    sees0[-1] = sees1[-1] = False
    assert sees0.sum() > 5 and (sees1 & ~sees0).sum() > 5
    np.testing.assert_array_equal(vis, sees0 | sees1)
    np.testing.assert_array_equal(view[sees0], 0)
    np.testing.assert_array_equal(view[~sees0 & sees1], 1)
    np.testing.assert_array_equal(view[~vis], -1)
    expect = np.where(sees0[:, None], g0, g1)
    expect = np.stack([np.clip(expect[:, 0], 0, 3), np.clip(expect[:, 1], 0, 2), np.ones(len(verts))], 1)
    desc = np.asarray(out.descriptors)
    np.testing.assert_allclose(desc[vis], expect[vis], atol=1e-4)
    np.testing.assert_array_equal(desc[~vis], 0.0)


def test_vertex_descriptor_errors():
    view = _view(-1.0, (0.0, 0.0), 1.0, np.ones((H, W)))
    with pytest.raises(InputError, match="at least one"):
        memory.vertex_descriptors(np.zeros((3, 3)), [])
    with pytest.raises(InputError, match="depth of view 0"):
        memory.vertex_descriptors(np.zeros((3, 3)), [view._replace(depth=jnp.ones((H + 1, W)))])
    with pytest.raises(InputError, match=r"\(V, 3\)"):
        memory.vertex_descriptors(np.zeros((3, 2)), [view])


def _sphere_seen(r: float):
    """A sphere of radius ``r`` at the origin and a view of it from a camera at z = -0.5
    looking +z, its depth by ray-sphere intersection."""
    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=r, resolution=12)
    v, u = np.mgrid[0:H, 0:W]
    d = np.stack([(u - 19.5) / F, (v - 14.5) / F, np.ones_like(u, float)], -1)
    b = d @ np.array([0, 0, 0.5])
    a = (d * d).sum(-1)
    disc = b * b - a * (0.25 - r * r)
    depth = np.where(disc > 0, (b - np.sqrt(np.maximum(disc, 0))) / a, np.nan).astype(np.float32)
    return mesh, _view(-0.5, (12.0, 2.0), 2.0, depth)


def test_memory_from_mesh_keeps_the_visible_front_of_a_sphere():
    r = 0.05
    mesh, view = _sphere_seen(r)
    mem = memory.memory_from_mesh(mesh, [view], depth_tolerance=0.003)
    valid = np.asarray(mem.valid)
    z = np.asarray(mesh.vertices)[:, 2]
    assert valid.sum() > 10
    assert np.all(z[valid] < 0.0)  # only the half facing the camera is seen
    assert not np.any(valid[z > 0.01])
    np.testing.assert_allclose(np.asarray(mem.metadata)[valid, 0], 2 * r, rtol=0.02)


# -- pooling ------------------------------------------------------------------------------------


def test_pool_memories():
    a = Memory(jnp.arange(8.0).reshape(4, 2), jnp.arange(4.0)[:, None], jnp.array([True, False, True, True]))
    b = Memory(jnp.full((2, 2), 9.0), jnp.full((2, 1), 5.0), jnp.array([False, True]))
    pooled = memory.pool_memories([a, b], capacity=6)
    np.testing.assert_array_equal(pooled.valid, [True, True, True, True, False, False])
    np.testing.assert_array_equal(pooled.descriptors[:4], [[0, 1], [4, 5], [6, 7], [9, 9]])
    np.testing.assert_array_equal(pooled.metadata[:4, 0], [0, 2, 3, 5])
    np.testing.assert_array_equal(pooled.descriptors[4:], 0)
    assert memory.pool_memories([a, b]).descriptors.shape == (4, 2)
    with pytest.raises(InputError, match="capacity 3"):
        memory.pool_memories([a, b], capacity=3)
    with pytest.raises(MismatchError, match="descriptor size"):
        memory.pool_memories([a, Memory(jnp.zeros((1, 3)), jnp.zeros((1, 1)), jnp.ones(1, bool))])


# -- hollow parts, surface samples, mode metadata -----------------------------------------------


def _cup(radius=0.036, height=0.09, wall=0.005, bottom=0.008):
    """A lathed open cup (outer radius, wall and floor thickness known), closed as a solid."""
    from vimex_jax.sim.objects import lathe

    return lathe([(0, 0), (radius, 0), (radius, height), (radius - wall, height), (radius - wall, bottom), (0, bottom)])


def test_bridged_distance_measures_a_hollow_across_when_it_fits_the_gripper():
    cup = _cup()
    samples = memory.sample_surface(cup, 3000, seed=1)
    n, p = samples.normals, samples.points
    r = np.linalg.norm(p[:, :2], axis=1)
    # Points on the outer wall's middle band, with horizontal outward normals.
    outer = (np.abs(n[:, 2]) < 1e-6) & (np.abs(r - 0.036) < 2e-3) & (p[:, 2] > 0.02) & (p[:, 2] < 0.08)
    outer &= np.einsum("ij,ij->i", n[:, :2], p[:, :2]) > 0
    assert outer.sum() > 50
    plain, esc = memory.antipodal_distances(cup, samples=samples)
    assert not esc[outer].any()
    np.testing.assert_allclose(plain[outer], 0.005, atol=6e-4)  # the wall (facets: a hair off)
    wide, _ = memory.antipodal_distances(cup, samples=samples, max_width=0.08)
    np.testing.assert_allclose(wide[outer], 0.072, atol=1.5e-3)  # the diameter
    narrow, _ = memory.antipodal_distances(cup, samples=samples, max_width=0.05)
    np.testing.assert_allclose(narrow[outer], plain[outer])  # does not fit: the wall again
    with pytest.raises(InputError, match="max_width"):
        memory.antipodal_distances(cup, max_width=0.0)


def test_bridging_stops_at_another_part():
    """Two 2 cm cubes 1 cm apart on the x axis: from the first's -x face the ray crosses it,
    the gap and the second. One part: bridged to 5 cm; two parts: 2 cm, the first cube only."""
    a = o3d.geometry.TriangleMesh.create_box(0.02, 0.02, 0.02).subdivide_midpoint(1)
    b = o3d.geometry.TriangleMesh.create_box(0.02, 0.02, 0.02).subdivide_midpoint(1).translate((0.03, 0, 0))
    v = np.concatenate([np.asarray(a.vertices), np.asarray(b.vertices)])
    f = np.concatenate([np.asarray(a.triangles), np.asarray(b.triangles) + len(a.vertices)])
    parts = np.r_[np.zeros(len(a.triangles), int), np.ones(len(b.triangles), int)]
    # The centre vertex of the first cube's -x face (subdivided, so its normal is exactly -x).
    start = np.flatnonzero((np.abs(v[:, 0]) < 1e-9) & (np.abs(v[:, 1] - 0.01) < 1e-9) & (np.abs(v[:, 2] - 0.01) < 1e-9))
    assert len(start) == 1
    one, _ = memory.antipodal_distances((v, f), max_width=0.08)
    two, _ = memory.antipodal_distances((v, f), max_width=0.08, triangle_parts=parts)
    np.testing.assert_allclose(one[start], 0.05, rtol=1e-4)
    np.testing.assert_allclose(two[start], 0.02, rtol=1e-4)
    with pytest.raises(InputError, match="triangle_parts"):
        memory.antipodal_distances((v, f), max_width=0.08, triangle_parts=parts[:-1])


def test_sample_surface_spreads_points_by_area_on_the_faces():
    sides = (0.1, 0.2, 0.4)
    box = o3d.geometry.TriangleMesh.create_box(*sides)
    s = memory.sample_surface(box, 7000, seed=0)
    pts, nrm = s.points, s.normals
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, rtol=1e-6)
    # Every point lies on the face its normal names, inside the box's extent.
    for axis, size in enumerate(sides):
        on = np.abs(nrm[:, axis]) > 0.999
        target = np.where(nrm[on, axis] > 0, size, 0.0)
        np.testing.assert_allclose(pts[on, axis], target, atol=1e-9)
        # Share of samples on this pair of faces = its share of the area (stratified: tight).
        area = 2 * np.prod([sides[a] for a in range(3) if a != axis])
        total = 2 * (0.1 * 0.2 + 0.1 * 0.4 + 0.2 * 0.4)
        assert abs(on.mean() - area / total) < 0.01
    assert np.all(pts >= -1e-9) and np.all(pts <= np.asarray(sides) + 1e-9)
    again = memory.sample_surface(box, 7000, seed=0)
    np.testing.assert_array_equal(again.points, pts)
    with pytest.raises(InputError, match="count"):
        memory.sample_surface(box, 0)


def test_antipodal_metadata_rows_and_memory_from_mesh_with_samples_and_modes():
    rows = memory.antipodal_metadata([0.004, 0.025, 0.2], facing=[False, True, False])
    k = len(memory.ANTIPODAL_EDGES)
    m = 2 * k  # each interval on both sides
    assert rows.shape == (3, 1 + 2 * m)
    np.testing.assert_allclose(rows[:, 0], [0.004, 0.025, 0.2])
    # The facing record's mode is in the second half; the last interval is open above.
    np.testing.assert_array_equal(rows[:, 1 : 1 + m].argmax(1), [0, k + 2, k - 1])
    np.testing.assert_allclose(rows[:, 1 : 1 + m].sum(1), 1.0)
    np.testing.assert_allclose(rows[:, 1 + m :], rows[:, :1] * rows[:, 1 : 1 + m])
    with pytest.raises(InputError, match="edges"):
        memory.antipodal_metadata([0.01], edges=(0.02, 0.01))
    with pytest.raises(InputError, match="facing"):
        memory.antipodal_metadata([0.01, 0.02], facing=[True])
    # memory_from_mesh with surface samples and mode rows: the sphere seen from z = -0.5.
    r = 0.05
    mesh, view = _sphere_seen(r)
    mem = memory.memory_from_mesh(mesh, [view], depth_tolerance=0.003, samples=500, modes=memory.ANTIPODAL_EDGES)
    valid = np.asarray(mem.valid)
    meta = np.asarray(mem.metadata)
    assert len(valid) == 500 and valid.sum() > 50 and meta.shape == (500, 1 + 4 * k)
    np.testing.assert_allclose(meta[valid, 0], 2 * r, rtol=0.03)
    assert np.all(meta[valid, k] == 1.0)  # 10 cm, facing free space: the first side's last mode


def test_facing_the_object_finds_the_cups_inner_wall():
    cup = _cup()
    s = memory.sample_surface(cup, 3000, seed=2)
    r = np.linalg.norm(s.points[:, :2], axis=1)
    side = (np.abs(s.normals[:, 2]) < 1e-6) & (s.points[:, 2] > 0.02) & (s.points[:, 2] < 0.08)
    outward = np.einsum("ij,ij->i", s.normals[:, :2], s.points[:, :2]) > 0
    outer, inner = side & outward & (np.abs(r - 0.036) < 2e-3), side & ~outward & (np.abs(r - 0.031) < 2e-3)
    assert outer.sum() > 50 and inner.sum() > 50
    facing = memory.facing_the_object(cup, s)
    assert not facing[outer].any() and facing[inner].all()
    # The same question the visible routine asks of the scene, from the same start and reach.
    import inspect

    from vimex_jax.grasp import visible

    params = inspect.signature(memory.facing_the_object).parameters
    assert (params["start"].default, params["reach"].default) == (visible._CAVITY_START, visible._CAVITY_REACH)


def test_shape_metadata_measures_the_scans_samples_as_the_records_are():
    """The cup's scan (memory.shape_model): each sample's row is what antipodal_distances and
    antipodal_metadata give the same surface points, with the same options: across the hollow
    (7.2 cm) on the outer wall with max_width, the wall (5 mm) without; an open sheet's rays
    escape and get zero rows."""
    cup = _cup()
    scan = memory.shape_model(cup, 2000, seed=3)
    s = memory.sample_surface(cup, 2000, seed=3)  # the scan's own samples, with their faces
    np.testing.assert_allclose(scan.points, s.points, atol=1e-7)
    dist, esc = memory.antipodal_distances(cup, max_width=0.08, samples=s)
    want = memory.antipodal_metadata(dist, memory.ANTIPODAL_EDGES, memory.facing_the_object(cup, s))
    got = memory.shape_metadata(cup, scan, max_width=0.08, modes=memory.ANTIPODAL_EDGES)
    assert got.shape == (2000, 1 + 4 * len(memory.ANTIPODAL_EDGES)) and got.dtype == np.float32 and not esc.any()
    np.testing.assert_allclose(got, want, atol=1e-6)
    r = np.linalg.norm(s.points[:, :2], axis=1)
    outer = (np.abs(s.normals[:, 2]) < 1e-6) & (np.abs(r - 0.036) < 2e-3) & (s.points[:, 2] > 0.02) & (s.points[:, 2] < 0.08)
    outer &= np.einsum("ij,ij->i", s.normals[:, :2], s.points[:, :2]) > 0
    assert outer.sum() > 30
    np.testing.assert_allclose(got[outer, 0], 0.072, atol=1.5e-3)
    plain = memory.shape_metadata(cup, scan)  # no options: the first hit, one column
    assert plain.shape == (2000, 1)
    np.testing.assert_allclose(plain[outer, 0], 0.005, atol=6e-4)
    sheet = o3d.geometry.TriangleMesh.create_box(0.05, 0.05, 0.001)
    sheet.triangles = o3d.utility.Vector3iVector(np.asarray(sheet.triangles)[:2])  # one face of the box: open
    flat = memory.shape_metadata(sheet, memory.shape_model(sheet, 50))
    assert np.all(flat == 0.0)
    with pytest.raises(InputError, match="shape points and normals"):
        memory.shape_metadata(cup, scan._replace(normals=scan.normals[:, :2]))


# -- the scan's part labels from scribbles --------------------------------------------------------


def test_scribble_points_put_the_strokes_back_in_the_mesh_frame():
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.4, 0.9, (H, W)).astype(np.float32)
    depth[5, 10] = np.nan  # a scribbled pixel without depth is dropped
    scribble = np.zeros((H, W), bool)
    scribble[5, 6:14] = scribble[20:23, 30] = True
    angle = 0.7
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]], np.float32)
    w2c = se3.pose(jnp.asarray(rot), jnp.array([0.1, -0.2, 0.5]))
    view = _view(-1.0, (0.0, 0.0), 1.0, depth)._replace(world_to_camera=w2c)
    pts = memory.scribble_points(view, scribble)
    rows, cols = np.nonzero(scribble & np.isfinite(depth))
    assert pts.shape == (len(rows), 3) == (10, 3)
    z = depth[rows, cols]
    expect = np.stack([(cols - 19.5) * z / F, (rows - 14.5) * z / F, z], 1)
    np.testing.assert_allclose(np.asarray(se3.transform_points(w2c, jnp.asarray(pts))), expect, atol=1e-5)
    with pytest.raises(InputError, match=r"bool mask of the photo's size \(30, 40\)"):
        memory.scribble_points(view, scribble[:, :20])
    with pytest.raises(InputError, match="bool mask"):
        memory.scribble_points(view, scribble.astype(np.uint8))


def _boxes(*boxes, count: int, seed: int = 0):
    """Surface samples of a union of axis-aligned boxes ``(low corner, high corner, part)``:
    points, normals and each sample's part (the box whose face it lies on)."""
    from vimex_jax.sim.pieces import Piece, piece_mesh, translation

    meshes = [piece_mesh(Piece("box", tuple((np.subtract(hi, lo) / 2).tolist()),
                               translation(*((np.add(lo, hi)) / 2)), part)) for lo, hi, part in boxes]
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    v = np.concatenate([m.vertices for m in meshes])
    f = np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)])
    face_part = np.concatenate([np.full(len(m.triangles), part) for m, (_, _, part) in zip(meshes, boxes)])
    s = memory.sample_surface((v, f), count, seed)
    return s.points, s.normals, face_part[s.faces]


def _check_probabilities(p, parts: int, samples: int):
    assert p.shape == (parts, samples) and p.dtype == np.float32
    assert np.all(p >= 0) and np.all(p <= 1) and np.all(p.sum(0) <= 1 + 1e-5)


def test_scribbles_on_a_handle_leave_the_body_it_touches_unlabelled():
    # A hammer: a 10 x 3 x 3 cm head, a 2.4 x 2 x 20 cm handle standing on it, sunk 5 mm in.
    pts, nrm, part = _boxes(((-0.05, -0.015, 0.0), (0.05, 0.015, 0.03), 0),
                            ((-0.012, -0.01, 0.025), (0.012, 0.01, 0.225), 1), count=8192)
    # Strokes down the handle's four sides (as seen from all around), from 1 cm above the head.
    z, across = np.linspace(0.04, 0.21, 60), np.zeros(60)
    strokes = np.concatenate([np.stack([across, np.full(60, s * 0.01), z], 1) for s in (-1, 1)]
                             + [np.stack([np.full(60, s * 0.012), across, z], 1) for s in (-1, 1)])
    p = memory.scribble_parts(pts, nrm, [strokes])
    _check_probabilities(p, 1, len(pts))
    on_handle = (part == 1) & (pts[:, 2] > 0.035) & (pts[:, 2] < 0.215)
    assert np.all(p[0, on_handle] > 0.5)
    # The head away from the handle's root: below its top face's rim or beyond the root's ends.
    head = (part == 0) & ((pts[:, 2] < 0.02) | (np.abs(pts[:, 0]) > 0.025))
    near = np.min(np.linalg.norm(pts[head][:, None] - strokes[None], axis=-1), axis=1) < 0.03
    assert near.sum() > 300  # many of them lie within 3 cm of a stroke in space ...
    assert np.all(p[0, head] < 0.5) and np.mean(p[0, head] < 0.01) > 0.99  # ... and none reads "handle"
    # Without the cost of the concave crease the label runs twice as far over the root.
    flat = memory.scribble_parts(pts, nrm, [strokes], concave_cost=0.0)
    assert np.sum(flat[0, part == 0] > 0.5) > 1.5 * np.sum(p[0, part == 0] > 0.5)


def test_two_arms_close_in_space_but_far_along_the_surface_keep_their_labels():
    # A U lying on its side: two arms 3 mm thick, 5 mm apart, joined at x < 0; the lower one
    # 1 cm longer, so their end faces do not lie in one plane (a graph sees no gap there).
    arms = (((0.0, -0.02, 0.008), (0.1, 0.02, 0.011), 0), ((0.0, -0.02, 0.0), (0.11, 0.02, 0.003), 1),
            ((-0.004, -0.02, 0.0), (0.001, 0.02, 0.011), 2))
    pts, nrm, part = _boxes(*arms, count=1024)
    from vimex_jax.geometry import surface_graph

    h = surface_graph.sample_spacing(pts)
    assert 2 * h < 0.005 < 3 * h  # the gap is within the graph's reach: only the normals keep it shut
    # Each arm scribbled on its inner face at the open end, 5 mm from the other arm's strokes.
    x = np.linspace(0.06, 0.095, 15)
    a = np.stack([x, np.zeros_like(x), np.full_like(x, 0.008)], 1)
    b = np.stack([x, np.zeros_like(x), np.full_like(x, 0.003)], 1)
    p = memory.scribble_parts(pts, nrm, [a, b])
    _check_probabilities(p, 2, len(pts))
    # Around the strokes (the arms' outer halves), each arm reads its own part, never the other's.
    label = np.argmax(np.concatenate([p, 1 - p.sum(0, keepdims=True)]), axis=0)
    outer = pts[:, 0] > 0.05
    assert np.all(label[outer & (part == 0)] == 0) and np.all(label[outer & (part == 1)] == 1)
    assert np.all(p[1, part == 0] < 0.5) and np.all(p[0, part == 1] < 0.5)
    # Facing faces are kept apart twice over: by the normals' test and by the fold's cost (the
    # jump from one inner face to the other is concave). With neither, the graph jumps the gap.
    for cos, cost, apart in ((-0.5, 0.0, True), (-1.01, memory.CONCAVE_COST, True), (-1.01, 0.0, False)):
        graph = surface_graph.surface_graph(pts, nrm, h, min_normal_cos=cos, concave_cost=cost)
        g = surface_graph.geodesic_distances(graph, pts, [a], attach=2 * h)[0]
        below = (part == 1) & (pts[:, 0] > 0.06) & (pts[:, 0] < 0.08) & (pts[:, 2] > 0.002)
        assert (np.min(g[below]) > 0.015) == apart  # the inner face 5 mm under a's strokes


def test_scribble_parts_reject_bad_input_by_name():
    pts, nrm, _ = _boxes(((0.0, 0.0, 0.0), (0.05, 0.05, 0.05), 0), count=256)
    strokes = pts[:5]
    p = memory.scribble_parts(pts, nrm, [strokes, np.zeros((0, 3))])
    _check_probabilities(p, 2, len(pts))
    assert not p[1].any()  # a part with no strokes
    bad_points = pts.copy()
    bad_points[3, 1] = np.nan
    zero, infinite = nrm.copy(), nrm.copy()
    zero[7] = 0.0
    infinite[2, 0] = np.inf
    for args, kwargs, match in (
        ((bad_points, nrm, [strokes]), {}, r"points must be a finite \(S, 3\)"),
        ((pts[:, :2], nrm, [strokes]), {}, r"points must be a finite \(S, 3\)"),
        ((pts, nrm[:-1], [strokes]), {}, r"normals must be finite, non-zero and match the points \(256, 3\)"),
        ((pts, zero, [strokes]), {}, "normals must be finite, non-zero"),
        ((pts, infinite, [strokes]), {}, "normals must be finite"),
        ((pts, nrm, []), {}, "no parts"),
        ((pts, nrm, [strokes * np.nan]), {}, "part 0's scribbled points must be finite"),
        ((pts, nrm, [strokes]), {"radius": 0.0}, "radius and softness must be positive"),
        ((pts, nrm, [strokes]), {"softness": -1.0}, "radius and softness must be positive"),
    ):
        with pytest.raises(InputError, match=match):
            memory.scribble_parts(*args, **kwargs)


def test_scribbles_on_the_exemplar_views_label_the_scan_as_its_mesh_is_labelled():
    from vimex_jax.demo import _posed_views
    from vimex_jax.sim import exemplar_views, memory_input, render, scribbles_from_parts

    small = render.default_intrinsics(320, 240, 300.0)
    views = exemplar_views("mug_blue", 4, seed=0, intrinsics=small)
    scan = memory_input(views)
    spatial = np.zeros((len(views), 2, 2, 1), np.float32)
    crops = preprocess.CropTransform(np.zeros((len(views), 2), np.float32), np.ones(len(views), np.float32),
                                     np.ones(len(views), bool))
    posed = _posed_views(views, scan, spatial, crops)
    names = views[0].objects[0].object.part_names
    strokes = [np.concatenate([memory.scribble_points(posed[k], scribbles_from_parts(v, part, seed=k))
                               for k, v in enumerate(views) if v.part_mask(0, part).any()]) for part in names]
    surface = memory.shape_model((scan.vertices, scan.triangles), count=2048)
    labels = memory.scribble_parts(surface.points, surface.normals, strokes)
    # The truth: the part of the mesh face each sample lies on.
    mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(np.asarray(scan.vertices, np.float32)),
                                       o3d.core.Tensor(np.asarray(scan.triangles, np.int32)))
    rays = o3d.t.geometry.RaycastingScene()
    rays.add_triangles(mesh)
    face = rays.compute_closest_points(o3d.core.Tensor(np.asarray(surface.points, np.float32)))["primitive_ids"].numpy()
    truth = np.asarray(scan.triangle_parts)[face]
    said = np.argmax(np.concatenate([labels, 1 - labels.sum(0, keepdims=True)]), axis=0)  # len(names): none
    handle, h = truth == names.index("handle"), names.index("handle")
    # Of the labelled samples 91 % carry their own part; 93 % of the handle reads handle and 8 %
    # of the body does (the body's strip beside the handle's roots), 15 % of all reads none.
    labelled = said < len(names)
    assert np.mean(said[labelled] == truth[labelled]) > 0.88
    assert np.mean(said[handle] == h) > 0.9 and np.mean(said[~handle] == h) < 0.1
