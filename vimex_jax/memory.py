"""Memory records ``(z_i, R_i)`` from scanned objects (paper sections 4 and A.3.1).

For grasping, every vertex of an object's mesh becomes a record: its spatial descriptor (sampled
in the nearest posed photo that sees it) and its antipodal distance (follow the inward normal to
the far side of the mesh). Records of several objects are pooled into one fixed-size
:class:`Memory` that the metadata field (``fields.py``, section 5.3) reads.

Open3D is needed only for :func:`antipodal_distances` and is imported there.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from vimex_jax.errors import InputError, MismatchError
from vimex_jax.features import preprocess
from vimex_jax.geometry import camera, se3
from vimex_jax.geometry import surface_graph as sg
from vimex_jax.geometry.register import ShapeModel


class Memory(NamedTuple):
    """A padded set of records.

    descriptors: (M, D) spatial descriptors z_i.
    metadata:    (M, R) metadata R_i (for grasping R = 1: the antipodal distance, metres).
    valid:       (M,) False for padding; padded rows are ignored by every consumer.
    """

    descriptors: Float[Array, "M D"]
    metadata: Float[Array, "M R"]
    valid: Bool[Array, "M"]


# -- antipodal distances ------------------------------------------------------------------------


def _legacy_mesh(mesh: Any):
    import open3d as o3d

    if isinstance(mesh, o3d.geometry.TriangleMesh):
        out = o3d.geometry.TriangleMesh(mesh)
    elif isinstance(mesh, o3d.t.geometry.TriangleMesh):
        out = mesh.to_legacy()
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        v = np.asarray(mesh[0], dtype=np.float64)
        f = np.asarray(mesh[1])
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise InputError(f"mesh vertices must have shape (V, 3) with V > 0, got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
            raise InputError(f"mesh faces must be integer indices of shape (F, 3), got {f.shape} {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise InputError(f"mesh faces index vertices 0..{len(v) - 1} but hold {f.min()}..{f.max()}")
        out = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    else:
        raise InputError(
            f"mesh must be an open3d TriangleMesh or a (vertices (V,3), faces (F,3)) pair, got {type(mesh).__name__}"
        )
    if len(out.vertices) == 0 or len(out.triangles) == 0:
        raise InputError("mesh has no vertices or no triangles")
    return out


def antipodal_distances(
    mesh: Any,
    nudge: float | None = None,
    *,
    max_width: float | None = None,
    triangle_parts: Any = None,
    samples: "SurfaceSamples | None" = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Antipodal distance of every vertex (section A.3.1), and which rays escaped.

    mesh: an ``open3d.geometry.TriangleMesh`` (legacy or tensor) or ``(vertices (V,3), faces
    (F,3))``; vertex normals are computed from the triangles when missing, so faces must be
    wound consistently with outward normals (counter-clockwise seen from outside).
    A ray starts ``nudge`` metres inside along ``-n`` (default 1e-5 x the bounding-box diagonal,
    so it does not hit the vertex's own triangles) and the first hit is the far side.

    Hollow parts. For a mug's outer wall the first hit is the inner wall, 5 mm in, and a grasp
    centred on that closes a flat finger pad on the concave inside. With ``max_width`` (the
    gripper's opening, metres) the ray walks on through hollows: the distance is the farthest
    point within ``max_width`` where the ray leaves the solid, so the mug's body measures its
    diameter when that fits the gripper and its wall when it does not (a pan). The walk stops at
    the first triangle of another part (``triangle_parts`` (F,) labels; default: one part), so a
    handle is never measured together with the body behind it. Without ``max_width`` the first
    hit is taken, as the section writes.

    ``samples`` (from :func:`sample_surface`) measures those surface points along their face
    normals instead of the vertices.

    Returns ``distances (V,)`` float32 metres (0 where escaped) and ``escaped (V,)`` bool — the
    ray left the mesh (open mesh, inward normals, or a vertex on a sharp edge).
    """
    import open3d as o3d

    legacy = _legacy_mesh(mesh)
    if not legacy.has_vertex_normals():
        legacy.compute_vertex_normals()
    v = np.asarray(legacy.vertices, dtype=np.float64)
    n = np.asarray(legacy.vertex_normals, dtype=np.float64)
    faces = np.asarray(legacy.triangles)
    if nudge is None:
        nudge = 1e-5 * float(np.linalg.norm(v.max(0) - v.min(0)))
    if samples is None:
        start_face = np.zeros(len(v), np.int64)
        start_face[faces.reshape(-1)] = np.repeat(np.arange(len(faces)), 3)
    else:
        v, n, start_face = (np.asarray(a) for a in samples)
        v, n = v.astype(np.float64), n.astype(np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    rays = np.concatenate([v - nudge * n, -n], axis=1).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    escaped = ~np.isfinite(t_hit)
    dist = np.where(escaped, 0.0, t_hit + nudge).astype(np.float32)
    if max_width is None:
        return dist, escaped
    if not max_width > 0:
        raise InputError(f"antipodal_distances: max_width must be > 0 metres, got {max_width}")
    if triangle_parts is None:
        labels = np.zeros(len(faces), np.int64)
    else:
        labels = np.asarray(triangle_parts).reshape(-1)
        if labels.shape != (len(faces),):
            raise InputError(f"triangle_parts must have one label per face ({len(faces)}), got shape {np.shape(triangle_parts)}")
    bridged = _bridged_distances(scene, rays, np.asarray(legacy.vertices), faces, labels[start_face],
                                 labels, float(max_width), nudge)
    dist = np.where(escaped, 0.0, np.maximum(dist, bridged)).astype(np.float32)
    return dist, escaped


def _bridged_distances(scene, rays, vertices, faces, start_part, labels, max_width: float, nudge: float) -> np.ndarray:
    """Per ray: the farthest exit from the solid within ``max_width`` before a triangle of
    another part than ``start_part`` (see :func:`antipodal_distances`); 0 where there is none."""
    import open3d as o3d

    hits = scene.list_intersections(o3d.core.Tensor(rays))
    splits = hits["ray_splits"].numpy()
    t = hits["t_hit"].numpy().astype(np.float64)
    prim = hits["primitive_ids"].numpy().astype(np.int64)
    tri = vertices[faces]
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    leaving = np.einsum("hk,hk->h", face_normal[prim], rays[np.repeat(np.arange(len(rays)), np.diff(splits)), 3:]) > 0
    out = np.zeros(len(rays))
    for r in range(len(rays)):
        lo, hi = splits[r], splits[r + 1]
        order = lo + np.argsort(t[lo:hi], kind="stable")
        depth = 1  # the ray starts inside the solid
        for h in order:
            if labels[prim[h]] != start_part[r] or t[h] + nudge > max_width:
                break
            depth += -1 if leaving[h] else 1
            if depth <= 0:
                out[r] = t[h] + nudge
                depth = 0
    return out


#: Lower edges (metres) of the antipodal-distance modes of :func:`antipodal_metadata`.
ANTIPODAL_EDGES = (0.0, 0.01, 0.02, 0.03, 0.045, 0.06, 0.08)


def antipodal_metadata(distances: Any, edges: Sequence[float] = ANTIPODAL_EDGES, facing: Any = None) -> np.ndarray:
    """Metadata rows ``[R, 1_1 … 1_M, R·1_1 … R·1_M]`` (V, 1 + 2M) for antipodal distances ``R``
    (V,): M = 2K modes, the K intervals of ``edges`` (the last one open above) on each of two
    sides — records whose outward normal looks into free space (modes 1..K) and records that
    face the object across a cavity (``facing``, (V,) bool, e.g. a mug's inner wall; modes
    K+1..2K; default: none do).

    The metadata field is an expectation over records (section 5.3). Of the plain ``[R]`` it
    keeps only the mean, and where the records split — a mug's outer wall matches records of
    its 7 cm diameter and of its 5 mm inner wall alike — the mean (3 cm) is neither. Of these
    rows the expectation keeps the distribution: ``E[1_m]`` is the probability of mode m and
    ``E[R·1_m] / E[1_m]`` its mean distance. The side lets a consumer keep the modes of records
    that lie like the scene's surface: the visible grasp routine reads only the facing modes at
    a contact that faces the object across a cavity and only the others elsewhere. Column 0 is
    still ``E[R]``, so a consumer that reads only it sees the plain field
    (:func:`vimex_jax.grasp.affordance.antipodal_modes` reads the rest).
    """
    r = np.asarray(distances, np.float32).reshape(-1)
    lo = np.asarray(edges, np.float32)
    if lo.ndim != 1 or len(lo) < 1 or np.any(np.diff(lo) <= 0):
        raise InputError(f"antipodal_metadata: edges must be increasing, got {edges!r}")
    face = np.zeros(len(r), bool) if facing is None else np.asarray(facing, bool).reshape(-1)
    if face.shape != r.shape:
        raise InputError(f"antipodal_metadata: facing must have one flag per distance ({len(r)}), got {np.shape(facing)}")
    hi = np.append(lo[1:], np.inf)
    onehot = ((r[:, None] >= lo) & (r[:, None] < hi)).astype(np.float32)
    onehot = np.concatenate([onehot * ~face[:, None], onehot * face[:, None]], axis=1)
    return np.concatenate([r[:, None], onehot, r[:, None] * onehot], axis=1)


def facing_the_object(mesh: Any, samples: "SurfaceSamples | None" = None, start: float = 0.008,
                      reach: float = 0.2) -> np.ndarray:
    """(V,) bool per vertex (or per sample): the ray along the outward normal, from ``start``
    metres out, meets the mesh again within ``reach`` — the record faces the object across a
    cavity (a mug's inner wall, a handle's inner side), as the visible grasp routine's
    ``cavity_width`` asks of the scene (the defaults are its start and reach)."""
    import open3d as o3d

    legacy = _legacy_mesh(mesh)
    if samples is None:
        if not legacy.has_vertex_normals():
            legacy.compute_vertex_normals()
        p, n = np.asarray(legacy.vertices), np.asarray(legacy.vertex_normals)
    else:
        p, n = np.asarray(samples.points), np.asarray(samples.normals)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    rays = np.concatenate([p + start * n, n], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.isfinite(t) & (t < reach - start)


class SurfaceSamples(NamedTuple):
    """Points on a mesh: points (S, 3), their faces' outward unit normals (S, 3), faces (S,)."""

    points: Float[np.ndarray, "S 3"]
    normals: Float[np.ndarray, "S 3"]
    faces: Int[np.ndarray, " S"]


def sample_surface(mesh: Any, count: int, seed: int = 0) -> SurfaceSamples:
    """``count`` points spread over the mesh by area (stratified, so the spread is even), with
    the normals of their faces.

    Records at the vertices describe a coarse mesh badly: a procedural cylinder has vertices on
    its two rims only, where the vertex normals point 45° off the wall. Surface samples give
    every face records in proportion to its area, each with the face's own normal.
    """
    if int(count) != count or count < 1:
        raise InputError(f"sample_surface: count must be a positive integer, got {count!r}")
    legacy = _legacy_mesh(mesh)
    v = np.asarray(legacy.vertices, dtype=np.float64)
    f = np.asarray(legacy.triangles)
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise InputError("sample_surface: the mesh has no area")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area) / area.sum()
    faces = np.minimum(np.searchsorted(cdf, (np.arange(count) + rng.random(count)) / count), len(f) - 1)
    a, b = rng.random(count), rng.random(count)
    flip = a + b > 1.0
    a, b = np.where(flip, 1.0 - a, a), np.where(flip, 1.0 - b, b)
    t = tri[faces]
    points = t[:, 0] + a[:, None] * (t[:, 1] - t[:, 0]) + b[:, None] * (t[:, 2] - t[:, 0])
    normals = cross[faces] / np.maximum(np.linalg.norm(cross[faces], axis=1, keepdims=True), 1e-30)
    return SurfaceSamples(points, normals, faces.astype(np.int64))


# -- descriptors from posed views ---------------------------------------------------------------


class PosedView(NamedTuple):
    """One photo of the scanned object with its descriptors.

    spatial:         (h, w, D) spatial descriptors of the object's crop.
    crop_transform:  the crop transform the featurizer used (image pixel → crop pixel).
    intrinsics:      ``camera.CameraIntrinsics`` of the photo.
    world_to_camera: (4, 4) pose mapping mesh (world) points into this camera's OpenCV frame.
    depth:           (H, W) metres (0/NaN missing), for the visibility test.
    """

    spatial: Float[Array, "h w D"]
    crop_transform: preprocess.CropTransform
    intrinsics: camera.CameraIntrinsics
    world_to_camera: Float[Array, "4 4"]
    depth: Float[Array, "H W"]


class VertexDescriptors(NamedTuple):
    """descriptors (V, D), zero where not visible; visible (V,); view (V,) index of the view
    sampled, -1 where none."""

    descriptors: Float[Array, "V D"]
    visible: Bool[Array, "V"]
    view: Int[Array, "V"]


def _view_sample(vertices, view: PosedView, patch_size: int, stride: int, tol):
    pts = se3.transform_points(view.world_to_camera, vertices)
    uv, z = camera.project(view.intrinsics, pts)
    row, col, inside = camera.pixel_index(view.intrinsics, uv)
    d = view.depth[row, col]
    h, w = view.spatial.shape[:2]
    gxy = camera.pixel_to_grid(view.crop_transform, uv, patch_size, stride)
    in_crop = (gxy[:, 0] >= -0.5) & (gxy[:, 0] <= w - 0.5) & (gxy[:, 1] >= -0.5) & (gxy[:, 1] <= h - 0.5)
    seen = inside & (z > 0) & camera.depth_valid(d) & (jnp.abs(z - jnp.where(camera.depth_valid(d), d, 0.0)) <= tol)
    seen = seen & in_crop & view.crop_transform.valid
    dist = jnp.linalg.norm(vertices - se3.camera_center(view.world_to_camera), axis=-1)
    return camera.sample_grid(view.spatial, gxy), seen, dist


_view_sample_jit = jax.jit(_view_sample, static_argnames=("patch_size", "stride"))


def vertex_descriptors(
    vertices: Float[Array, "V 3"],
    views: Sequence[PosedView],
    patch_size: int = 14,
    stride: int = 14,
    depth_tolerance: float = 0.01,
) -> VertexDescriptors:
    """Each vertex's descriptor from the nearest camera (by centre) whose photo sees it (A.3.1).

    A vertex is seen by a view when it projects inside the image and the crop, in front of the
    camera, onto valid depth within ``depth_tolerance`` metres of its own depth (so vertices
    hidden behind other surfaces are skipped). The descriptor is the bilinear sample of the
    view's spatial grid at the projection (``camera.sample_grid``, the same sampler the fields
    use). ``views`` holds :class:`PosedView` or plain 5-tuples in its field order.
    Raises ``InputError`` for no views, a bad vertex array, a depth image whose size does
    not match its intrinsics, or views of different descriptor sizes.
    """
    vertices = jnp.asarray(vertices, jnp.float32)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InputError(f"vertices must have shape (V, 3), got {tuple(vertices.shape)}")
    if len(views) == 0:
        raise InputError("vertex_descriptors needs at least one posed view")
    dims = {int(np.shape(v.spatial)[-1]) for v in views}
    if len(dims) != 1:
        raise InputError(f"all views must have the same descriptor size, got {sorted(dims)}")
    samples, seen, dist = [], [], []
    for i, view in enumerate(views):
        view = PosedView(*view)
        camera.check_image_size(view.intrinsics, view.depth, name=f"depth of view {i}")
        if np.shape(view.world_to_camera) != (4, 4):
            raise InputError(f"world_to_camera of view {i} must be 4x4, got {np.shape(view.world_to_camera)}")
        view = view._replace(
            spatial=jnp.asarray(view.spatial, jnp.float32),
            depth=jnp.asarray(view.depth, jnp.float32),
            world_to_camera=jnp.asarray(view.world_to_camera, jnp.float32),
        )
        s, ok, d = _view_sample_jit(vertices, view, patch_size, stride, depth_tolerance)
        samples.append(s)
        seen.append(ok)
        dist.append(d)
    seen_all = jnp.stack(seen)
    best = jnp.argmin(jnp.where(seen_all, jnp.stack(dist), jnp.inf), axis=0)
    visible = jnp.any(seen_all, axis=0)
    desc = jnp.take_along_axis(jnp.stack(samples), best[None, :, None], axis=0)[0]
    return VertexDescriptors(
        jnp.where(visible[:, None], desc, 0.0), visible, jnp.where(visible, best, -1).astype(jnp.int32)
    )


def memory_from_mesh(
    mesh: Any,
    views: Sequence[PosedView],
    patch_size: int = 14,
    stride: int = 14,
    depth_tolerance: float = 0.01,
    *,
    max_width: float | None = None,
    triangle_parts: Any = None,
    samples: int | None = None,
    seed: int = 0,
    modes: Sequence[float] | None = None,
) -> Memory:
    """Records of one scanned object: one per vertex that some view sees and whose antipodal ray
    hit the far side; metadata R = 1 (antipodal distance, metres). Others are marked invalid.
    ``max_width`` and ``triangle_parts`` measure hollow parts across (see
    :func:`antipodal_distances`). ``samples`` takes that many surface points
    (:func:`sample_surface` with ``seed``) as the records instead of the vertices. ``modes``
    (interval edges, e.g. :data:`ANTIPODAL_EDGES`) stores :func:`antipodal_metadata` rows
    instead of ``[R]``."""
    legacy = _legacy_mesh(mesh)
    points = None if samples is None else sample_surface(legacy, samples, seed)
    dist, escaped = antipodal_distances(legacy, max_width=max_width, triangle_parts=triangle_parts, samples=points)
    at = np.asarray(legacy.vertices) if points is None else points.points
    vd = vertex_descriptors(at, views, patch_size, stride, depth_tolerance)
    meta = dist[:, None] if modes is None else antipodal_metadata(dist, modes, facing_the_object(legacy, points))
    return Memory(vd.descriptors, jnp.asarray(meta), vd.visible & ~jnp.asarray(escaped))


def shape_model(mesh: Any, count: int = 8192, seed: int = 0):
    """The scanned object's surface as a :class:`~vimex_jax.geometry.register.ShapeModel`:
    ``count`` points spread over the mesh by area with their faces' outward normals, for
    registering the scan to a scene (``geometry.register``), completing the hidden side and
    finding the grasp's finger contacts on it (``grasp.contacts``). The contacts want them
    dense: a pad's first touch on a 1 cm handle falls between samples 5 mm apart
    (``docs/presets.md`` has the measurement behind the default count)."""
    legacy = _legacy_mesh(mesh)
    s = sample_surface(legacy, count, seed)
    area = float(legacy.get_surface_area())
    return ShapeModel(s.points.astype(np.float32), s.normals.astype(np.float32),
                      np.full(count, area / count, np.float32), np.ones(count, bool))


def shape_metadata(
    mesh: Any,
    shape: ShapeModel,
    *,
    max_width: float | None = None,
    triangle_parts: Any = None,
    modes: Sequence[float] | None = None,
) -> np.ndarray:
    """The metadata rows (S, R) of a scan's samples (``shape``, from :func:`shape_model` of the
    same ``mesh``), measured on the mesh as :func:`memory_from_mesh` measures its records (the
    same ``max_width``, ``triangle_parts`` and ``modes``, so the rows have the memory's layout):
    each sample's antipodal distance along its inward normal. A sample whose ray escapes the
    mesh gets a zero row (no distance), as an invalid record carries none.

    They travel with the task's scan (:class:`~vimex_jax.scan.Scan`) for users and tools that
    read the scanned instance's own antipodal distances; the engine's fields take theirs from
    the memory's records (section 5.3).
    """
    import open3d as o3d

    legacy = _legacy_mesh(mesh)
    points = np.asarray(shape.points, np.float64)
    normals = np.asarray(shape.normals, np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise InputError(f"shape_metadata: shape points and normals must be (S, 3), got {points.shape}, {normals.shape}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    faces = scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))["primitive_ids"].numpy()
    samples = SurfaceSamples(points, normals, faces.astype(np.int64))
    dist, escaped = antipodal_distances(legacy, max_width=max_width, triangle_parts=triangle_parts, samples=samples)
    meta = dist[:, None] if modes is None else antipodal_metadata(dist, modes, facing_the_object(legacy, samples))
    return np.where(escaped[:, None], 0.0, meta).astype(np.float32)


#: :func:`scribble_parts`' default radius (sample spacings) and cost of a concave fold
#: (spacings per unit of fold).
RADIUS = 25.0
CONCAVE_COST = 100.0


def scribble_points(view: PosedView, scribble: Any) -> np.ndarray:
    """The scribbled pixels of one posed photo as points (K, 3) in the mesh (world) frame of
    ``view.world_to_camera``: each pixel of ``scribble`` ((H, W) bool, the photo's size) with
    valid depth, back-projected (``camera.backproject``) and moved out of the camera. The
    strokes lie on the object's surface, so the points lie on its scan."""
    view = PosedView(*view)
    depth = np.asarray(view.depth, np.float32)
    mask = np.asarray(scribble)
    if mask.dtype != bool or mask.shape != depth.shape:
        raise InputError(f"scribble must be a bool mask of the photo's size {depth.shape}, got {mask.dtype} {mask.shape}")
    camera.check_image_size(view.intrinsics, depth, name="depth of the scribbled photo")
    pts = camera.backproject(jnp.asarray(depth), view.intrinsics, jnp.asarray(mask))
    cam = np.asarray(pts.points, np.float64)[np.asarray(pts.valid)]
    pose = np.asarray(view.world_to_camera, np.float64)
    return ((cam - pose[:3, 3]) @ pose[:3, :3]).astype(np.float32)  # R^T (p - t), row by row


def scribble_parts(points: Any, normals: Any, scribbled: Sequence[Any], radius: float = RADIUS,
                   softness: float = 2.0, concave_cost: float = CONCAVE_COST) -> np.ndarray:
    """Each scan sample's part probabilities ``p[A = A_n]`` (N, S) from the parts' scribbles:
    ``points`` (S, 3) and ``normals`` (S, 3) are the scan's samples and their outward normals,
    ``scribbled[n]`` (K_n, 3) part n's scribbled points in the scan's frame
    (:func:`scribble_points` of every photo it was drawn on, stacked).

    Distances run along the scan's surface, not through space (``geometry.surface_graph``): a
    graph joins samples a few spacings apart whose normals do not oppose, an edge over a
    concave fold costs ``concave_cost`` spacings more per unit of fold, each scribbled point
    starts at the samples within two spacings of it, and ``g_n`` is a sample's shortest path
    from part n's points, in sample spacings ``h`` (the median nearest-sample distance). Then
    ``p_n = exp(−g_n / softness) / (Σ_m exp(−g_m / softness) + exp(−radius / softness))``: the
    part whose strokes are nearest along the surface wins, with an edge ``softness`` spacings
    wide, and a sample more than ``radius`` spacings from every stroke leans to "none of the
    parts" (the remainder ``1 − Σ_n p_n``). So the strokes on a hammer's handle do not label the
    head beyond the handle's root, the top of a thin blade does not label its underside through it,
    and the parts nobody scribbled on stay unlabelled. A part with no scribbled point near the
    scan has probability 0 everywhere, as has a sample cut off from every stroke.

    ``radius`` (spacings): how far along the surface a part's label reaches from its strokes.
    ``concave_cost`` (spacings per unit of fold, see ``surface_graph.surface_graph``): parts
    meet at concave creases (a handle's root on a body, a cap on a neck), so a label that has
    to cross one pays several radii at a right-angled crease and stops there. Both defaults
    were chosen on the benchmark's train families (``benchmarks/part_labels.md``).
    ``softness`` (spacings): the width of the edges between parts and towards "none"; it moves
    no sample's most likely label, only how sharply the probabilities change there.

    These are what the person said, read on the scan itself, for ``TaskDescription.
    set_shape_parts``; the descriptor-based reading (``fields.scan_sample_parts``) instead
    asks each sample's descriptor which part's mean it resembles, which fails where two parts
    look alike (a mug's handle and its body are one colour). Raises InputError for non-finite or
    misshapen points, normals that do not match them or are zero, no parts, non-finite
    scribbled points, or a radius or softness that is not positive."""
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise InputError(f"scribble_parts: points must be a finite (S, 3) array with S >= 2, got shape {pts.shape}")
    nrm = np.asarray(normals, np.float64)
    if nrm.shape != pts.shape or not np.all(np.isfinite(nrm)) or not np.all(np.linalg.norm(nrm, axis=1) > 0):
        raise InputError(f"scribble_parts: normals must be finite, non-zero and match the points {pts.shape}, "
                         f"got shape {nrm.shape}")
    if not (radius > 0 and softness > 0):
        raise InputError(f"scribble_parts: radius and softness must be positive spacings, got {radius}, {softness}")
    if not len(scribbled):
        raise InputError("scribble_parts: no parts' scribbled points given")
    strokes = []
    for n, q in enumerate(scribbled):
        q = np.asarray(q, np.float64).reshape(-1, 3) if np.size(q) else np.zeros((0, 3))
        if not np.all(np.isfinite(q)):
            raise InputError(f"scribble_parts: part {n}'s scribbled points must be finite")
        strokes.append(q)
    h = sg.sample_spacing(pts)
    graph = sg.surface_graph(pts, nrm, h, concave_cost=concave_cost)
    g = sg.geodesic_distances(graph, pts, strokes, attach=2.0 * h) / h
    # exp(−g/softness) relative to the nearest stroke, so far samples do not underflow to 0/0.
    shift = np.minimum(g.min(axis=0), radius)
    e = np.exp(-(g - shift) / softness)
    none = np.exp(-(radius - shift) / softness)
    return (e / (e.sum(axis=0) + none)).astype(np.float32)


def pool_memories(memories: Sequence[Memory], capacity: int | None = None) -> Memory:
    """Pool several objects' records into one Memory (A.3.1): valid records first, in order,
    padded with invalid zero rows to ``capacity`` (default: the number of valid records).

    Raises ``MismatchError`` when descriptor or metadata sizes differ and ``InputError`` when the
    valid records do not fit in ``capacity``.
    """
    if len(memories) == 0:
        raise InputError("pool_memories needs at least one Memory")
    dims = {(int(np.shape(m.descriptors)[1]), int(np.shape(m.metadata)[1])) for m in memories}
    if len(dims) != 1:
        raise MismatchError(f"memories disagree on (descriptor size, metadata size): {sorted(dims)}")
    (d, r), = dims
    desc = np.concatenate([np.asarray(m.descriptors)[np.asarray(m.valid, bool)] for m in memories])
    meta = np.concatenate([np.asarray(m.metadata)[np.asarray(m.valid, bool)] for m in memories])
    count = len(desc)
    capacity = count if capacity is None else int(capacity)
    if count > capacity:
        raise InputError(f"{count} valid records do not fit in a memory of capacity {capacity}")
    pad = capacity - count
    return Memory(
        jnp.asarray(np.concatenate([desc, np.zeros((pad, d), desc.dtype)]), jnp.float32),
        jnp.asarray(np.concatenate([meta, np.zeros((pad, r), meta.dtype)]), jnp.float32),
        jnp.asarray(np.arange(capacity) < count),
    )
