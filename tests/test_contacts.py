"""Finger contacts on a registered scan (grasp.contacts): the pad model and its log-weight term."""

import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
import pytest

from vimex_jax.configs import replace_path
from vimex_jax.geometry import se3
from vimex_jax.grasp import GraspConfig, GripperConfig
from vimex_jax.grasp.config import (
    ALIGN_TEMPERATURE,
    CONE_WEIGHT,
    CONTACT_DEPTH,
    LEVER_WEIGHT,
    PAD_MARGIN,
    PIERCE_WEIGHT,
    SCAN_PART_WEIGHT,
)
from vimex_jax.grasp.contacts import pad_contacts, posed_surface, scan_contact_term
from vimex_jax.memory import shape_model
from vimex_jax.sim import GraspEvaluator, make_object, make_scene
from vimex_jax.sim.objects import lathe

GRIPPER = GripperConfig()
_contacts = jax.jit(jax.vmap(pad_contacts, in_axes=(None, 0, 0, None, None)))


@pytest.fixture(scope="module")
def slab():
    """A 4 cm thick slab, 8 × 8 cm, centred on the origin, its thin axis along x."""
    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.08, 0.08).translate((-0.02, -0.04, -0.04))
    m = shape_model(box, 6000)
    return posed_surface(jnp.asarray(m.points), jnp.asarray(m.normals), jnp.asarray(m.valid),
                         jnp.eye(4), jnp.bool_(True))


def _about_z(deg, shift=(0.0, 0.0, 0.0)):
    a = np.radians(deg)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return np.asarray(se3.pose(jnp.asarray(rot, jnp.float32), jnp.asarray(shift, jnp.float32)))


def test_pads_meet_the_slab_faces_at_the_closing_angle(slab):
    poses = np.stack([_about_z(0), _about_z(35), _about_z(0, (0, 0.06, 0)), _about_z(0)])
    widths = np.array([0.06, 0.08, 0.06, 0.03], np.float32)
    found, cos = _contacts(slab, jnp.asarray(poses), jnp.asarray(widths), GRIPPER, 0.002)
    found, cos = np.asarray(found), np.asarray(cos)
    # Square on: both pads land flat on the faces.
    assert found[0].all() and np.all(cos[0] > 0.99)
    # Turned 35° about the approach axis: both pads meet their face 35° off its normal.
    assert found[1].all()
    np.testing.assert_allclose(cos[1], np.cos(np.radians(35)), atol=0.03)
    # Moved 6 cm sideways, the 2 cm pads pass beside the slab; an opening narrower than the slab
    # starts both fingers inside it, where they touch nothing.
    for row in (2, 3):
        assert not found[row].any() and np.all(cos[row] == -1.0)


# The cone as it is, no margin kept in hand.
BARE = GraspConfig(cone_margin=0.0)


def _cone_term(surface, poses, widths, config=BARE):
    """The scan term without the charge for a scan inside the gripper (the slab's grasps sit
    their palm 5 mm into it, which the cone tests do not care about)."""
    from vimex_jax.grasp.contacts import scan_contacts

    c = scan_contacts(surface, poses, widths, config)
    return np.asarray(c.term) + PIERCE_WEIGHT * np.asarray(c.pierced)


def test_scan_term_is_zero_inside_the_cone_and_grows_outside(slab):
    config = BARE
    poses = jnp.asarray(np.stack([_about_z(0), _about_z(15), _about_z(35), _about_z(50)]))
    widths = jnp.full((4,), 0.07, jnp.float32)
    term = _cone_term(slab, poses, widths)
    # atan(0.4) = 21.8°: 0° and 15° are inside the cone, 35° and 50° outside, 50° worse.
    np.testing.assert_allclose(term[:2], 0.0, atol=1e-6)
    limit = 1 / np.sqrt(1 + 0.4**2)
    np.testing.assert_allclose(term[2], -CONE_WEIGHT * 2 * (limit - np.cos(np.radians(35))) / ALIGN_TEMPERATURE, rtol=0.15)
    assert term[3] < term[2] < 0
    # An empty surface (a refused registration) weighs nothing.
    empty = slab._replace(valid=jnp.zeros_like(slab.valid))
    np.testing.assert_array_equal(np.asarray(scan_contact_term(empty, poses, widths, config)), 0.0)


def test_the_cone_margin_and_the_pad_margin_make_the_scan_term_stricter(slab):
    """A margin on the cone weighs a contact 20° off (inside atan 0.4 = 21.8°) when 2° are kept
    in hand; the pad's margin (PAD_MARGIN, 1.5 mm) finds a face 1 mm beside the pad and misses
    one 2.5 mm beside it (a finger that meets nothing counts as the worst angle)."""
    widths = jnp.full((1,), 0.07, jnp.float32)
    turned = jnp.asarray(_about_z(20)[None])
    np.testing.assert_allclose(_cone_term(slab, turned, widths), 0.0, atol=1e-6)
    kept = _cone_term(slab, turned, widths, replace_path(BARE, "cone_margin", np.radians(2.0)))
    expected = -CONE_WEIGHT * 2 * (np.cos(np.arctan(0.4) - np.radians(2.0)) - np.cos(np.radians(20))) / ALIGN_TEMPERATURE
    np.testing.assert_allclose(kept, expected, rtol=0.3)
    assert kept[0] < 0
    # The slab's edge at y = -0.04 sits 1 mm, then 2.5 mm, beyond the pad's edge at y = -0.01.
    near = _cone_term(slab, jnp.asarray(_about_z(0, (0.0, 0.051, 0.0))[None]), widths)
    far = _cone_term(slab, jnp.asarray(_about_z(0, (0.0, 0.0525, 0.0))[None]), widths)
    limit = 1 / np.sqrt(1 + 0.4**2)
    np.testing.assert_allclose(far, -CONE_WEIGHT * 2 * (limit + 1) / ALIGN_TEMPERATURE, rtol=1e-4)
    assert near[0] > far[0] + 10


def test_posed_surface_moves_the_samples_and_a_refused_fit_leaves_none(slab):
    pose = _about_z(90, (0.1, 0.0, 0.5))
    moved = posed_surface(slab.points, slab.normals, slab.valid, jnp.asarray(pose), jnp.bool_(True))
    np.testing.assert_allclose(np.asarray(moved.points), np.asarray(slab.points) @ pose[:3, :3].T + pose[:3, 3], atol=1e-6)
    np.testing.assert_allclose(np.asarray(moved.normals), np.asarray(slab.normals) @ pose[:3, :3].T, atol=1e-6)
    refused = posed_surface(slab.points, slab.normals, slab.valid, jnp.asarray(pose), jnp.bool_(False))
    assert not np.asarray(refused.valid).any()


def test_a_stretched_fit_stretches_the_samples_and_keeps_normals_on_the_surface():
    # A sphere stretched to an ellipsoid: each placed sample lies on it, and its normal is the
    # ellipsoid's (the gradient of Σ (x/a)², not the sphere's normal stretched).
    sphere = shape_model(o3d.geometry.TriangleMesh.create_sphere(0.05, 40), 1500)
    scale = np.array([1.3, 0.8, 1.1], np.float32)
    pose = _about_z(30, (0.0, 0.1, 0.6))
    placed = posed_surface(jnp.asarray(sphere.points), jnp.asarray(sphere.normals), jnp.asarray(sphere.valid),
                           jnp.asarray(pose), jnp.bool_(True), jnp.asarray(scale))
    local = (np.asarray(placed.points) - pose[:3, 3]) @ pose[:3, :3]
    np.testing.assert_allclose(local, sphere.points * scale, atol=1e-6)
    gradient = local / (0.05 * scale) ** 2
    want = gradient / np.linalg.norm(gradient, axis=1, keepdims=True)
    got = np.asarray(placed.normals) @ pose[:3, :3]
    assert np.mean(np.sum(got * want, axis=1)) > 0.999  # a polygonised sphere: facets tilt a little
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-5)


def _grasps_around(obj_to_cam, points, rng, n):
    """Grasps closing in random, roughly horizontal directions (object frame, z up), their
    centres scattered about the object's middle; camera frame."""
    x = np.concatenate([rng.normal(size=(n, 2)), rng.normal(0, 0.3, (n, 1))], 1)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    a = rng.normal(size=(n, 3))
    z = a - np.sum(a * x, 1, keepdims=True) * x
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y = np.cross(z, x)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x, y, z
    poses[:, :3, 3] = points[rng.integers(0, len(points), n)] * 0.5 + points.mean(0) * 0.5
    return obj_to_cam @ poses


def _patch_angle(radius, half_width, depth):
    """Degrees: the squarest normal a flat pad meets inside a cylinder of ``radius`` when its
    contact patch reaches ``depth`` behind its corners' first touch."""
    first = np.sqrt(radius**2 - half_width**2)
    return np.degrees(np.arcsin(np.sqrt(max(radius**2 - (first + depth) ** 2, 0.0)) / radius))


def test_a_pad_inside_a_concave_wall_touches_with_its_corners():
    """Pinching a cup's wall: the inner pad is flat and the wall curves towards it, so the pad's
    corners touch first, where the wall's normal is asin(w / 2r) off the closing direction
    (30° for a 2 cm pad in a 2 cm radius), outside the friction cone (21.8°). The default
    patch is shallow, as a ray cast from the pad finds the contact; a 2 mm patch reaches the
    pad's middle and calls the pinch square."""
    from vimex_jax.sim.objects import lathe

    r_in, wall = 0.02, 0.005
    cup = lathe([(0, 0), (r_in + wall, 0), (r_in + wall, 0.06), (r_in, 0.06), (r_in, 0.005), (0, 0.005)], 256)
    m = shape_model((cup.vertices, cup.triangles), 20000)
    surface = posed_surface(jnp.asarray(m.points), jnp.asarray(m.normals), jnp.asarray(m.valid), jnp.eye(4),
                            jnp.bool_(True))
    # Closing along +x through the wall at x = 2.25 cm, approaching from above (gripper z = -z).
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], np.float32).T
    pose[:3, 3] = (r_in + wall / 2, 0.0, 0.045)
    half = 0.5 * GRIPPER.finger_width
    for depth, square in ((CONTACT_DEPTH, False), (0.002, True)):
        found, cos = _contacts(surface, jnp.asarray(pose[None]), jnp.asarray([0.03]), GRIPPER, depth)
        angle = np.degrees(np.arccos(np.clip(np.asarray(cos[0]), -1, 1)))
        assert np.asarray(found[0]).all() and angle[1] < 3.0  # the outer pad meets the convex side squarely
        assert abs(angle[0] - _patch_angle(r_in, half, depth)) < 3.0, (depth, angle)
        assert (angle[0] < np.degrees(np.arctan(0.4))) == square


def _own_scan(name):
    """A scene of the one object ``name``, and its scan posed where the object stands: the
    scene, its placed object, the scan (``memory.shape_model``) and the posed surface."""
    scene = make_scene([name], seed=2)
    placed = scene.objects[0]
    model = shape_model((make_object(name).vertices, make_object(name).triangles))
    surface = posed_surface(jnp.asarray(model.points), jnp.asarray(model.normals), jnp.asarray(model.valid),
                            jnp.asarray(placed.object_to_camera, jnp.float32), jnp.bool_(True))
    return scene, placed, model, surface


@pytest.mark.parametrize("name", ["mug_red", "drill_red"])
def test_scan_contacts_agree_with_the_mesh_referee(name):
    """On the object's own scan at its true pose, the antipodal verdict of the two pads agrees
    with the referee's ray-cast one (sim.GraspEvaluator) on most grasps."""
    scene, placed, model, surface = _own_scan(name)
    rng = np.random.default_rng(0)
    poses = _grasps_around(placed.object_to_camera, np.asarray(model.points), rng, 400)
    widths = np.full(len(poses), 0.08)
    referee = GraspEvaluator(scene).evaluate(poses, widths, 0, make_object(name).part_names[0])
    found, cos = _contacts(surface, jnp.asarray(poses, jnp.float32), jnp.asarray(widths, jnp.float32), GRIPPER,
                          CONTACT_DEPTH)
    limit = 1 / np.sqrt(1 + 0.4**2)
    ours = np.asarray(found).all(1) & (np.asarray(cos) >= limit).all(1)
    theirs = np.asarray(referee.antipodal)
    assert 0.15 < theirs.mean() < 0.85  # the grasps are a real mix of both verdicts
    assert np.mean(ours == theirs) > 0.9
    assert np.mean(ours[theirs]) > 0.8  # most of the referee's antipodal grasps are ours too


def test_a_scan_through_the_gripper_is_charged():
    """A plate 4 cm thick and 3 cm tall between the fingers: a pad 1 mm into its face pierces
    it, one 3 mm in too, and so does the palm lowered onto its edge; a pierced grasp's term is
    lower by ``PIERCE_WEIGHT``."""
    from vimex_jax.grasp.contacts import scan_contacts

    box = o3d.geometry.TriangleMesh.create_box(0.04, 0.08, 0.03).translate((-0.02, -0.04, -0.015))
    m = shape_model(box, 20000)
    plate = posed_surface(jnp.asarray(m.points), jnp.asarray(m.normals), jnp.asarray(m.valid), jnp.eye(4),
                          jnp.bool_(True))
    # Widths 6 cm (clear), 3.8 cm (pads 1 mm in), 3.4 cm (3 mm in); then 6 cm with the palm
    # 3 cm higher, its face 2 cm into the plate from below.
    poses = jnp.asarray(np.stack([_about_z(0)] * 3 + [_about_z(0, (0, 0, 0.03))]))
    widths = jnp.asarray([0.06, 0.038, 0.034, 0.06], jnp.float32)
    hit = scan_contacts(plate, poses, widths, BARE)
    np.testing.assert_array_equal(np.asarray(hit.pierced), [False, True, True, True])
    # The clear grasp and the lowered palm close square on the faces: only the charge differs;
    # pads started inside the plate find no square face and are charged the cone's term too.
    term = np.asarray(hit.term)
    np.testing.assert_allclose(term[[0, 3]], [0.0, -PIERCE_WEIGHT], atol=1e-5)
    assert np.all(term[1:3] <= -PIERCE_WEIGHT)
    # A refused fit pierces nothing.
    refused = plate._replace(valid=jnp.zeros_like(plate.valid))
    assert not np.asarray(scan_contacts(refused, poses, widths, BARE).pierced).any()


def test_the_scan_inside_the_gripper_agrees_with_the_referees_collisions():
    """On the red mug's own scan at its true pose, grasps the scan pierces are the ones the
    referee finds inside the mug (sim.GraspEvaluator, gripper points inside the mesh)."""
    from vimex_jax.grasp.contacts import scan_contacts

    name = "mug_red"
    scene, placed, model, surface = _own_scan(name)
    rng = np.random.default_rng(1)
    poses = _grasps_around(placed.object_to_camera, np.asarray(model.points), rng, 400)
    poses[:, :3, 3] -= poses[:, :3, 2] * rng.uniform(0.0, 0.1, (len(poses), 1))  # backed off along the approach
    widths = rng.uniform(0.02, 0.08, len(poses))
    referee = GraspEvaluator(scene).evaluate(poses, widths, 0, make_object(name).part_names[0])
    ours = np.asarray(scan_contacts(surface, jnp.asarray(poses, jnp.float32), jnp.asarray(widths, jnp.float32),
                                    GraspConfig()).pierced)
    inside = np.asarray(referee.colliding_points) > 0
    assert 0.15 < inside.mean() < 0.85  # a real mix of both verdicts
    assert np.mean(ours == inside) > 0.9
    assert np.mean(ours[np.asarray(referee.colliding_points) >= 3]) > 0.9  # the deep ones are all found


def test_a_bad_surface_is_refused_by_name(slab):
    from test_grasp import box_field, table_points

    from vimex_jax.errors import InputError
    from vimex_jax.grasp import infer_grasps

    field, (pts, ok) = box_field(), table_points()
    with pytest.raises(InputError, match="surface must be a ContactSurface"):
        infer_grasps(field, pts, ok, 0, jax.random.key(0), surface=(slab.points, slab.normals))
    with pytest.raises(InputError, match="surface points and normals"):
        infer_grasps(field, pts, ok, 0, jax.random.key(0), surface=slab._replace(normals=slab.normals[:10]))


def _halves(slab):
    """The slab's samples labelled by side: part 0 where y < 0, part 1 where y > 0 (and 0.5
    each within 2 mm of the seam), as (2, M) probabilities."""
    y = np.asarray(slab.points)[:, 1]
    p0 = np.where(y < -0.002, 0.9, np.where(y > 0.002, 0.1, 0.5)).astype(np.float32)
    return jnp.asarray(np.stack([p0, 1.0 - p0]))


def test_the_scan_part_term_reads_the_part_under_each_pad(slab):
    """Pads on the y < 0 half touch part 0 (term 0 for part 0, the full weight off for part 1);
    pads astride the seam lose half the weight per off-part finger; no labels, no valid sample
    or a zero weight give 0."""
    from vimex_jax.grasp.contacts import scan_contacts, scan_part_term

    labelled = slab._replace(part_prob=_halves(slab))
    # Pads 2 cm wide at y = -0.025 (all on part 0), at y = +0.025 (part 1), and a grasp closing
    # along y, one pad on each end of the slab.
    across = np.asarray(se3.pose(jnp.asarray([[0, 1, 0], [1, 0, 0], [0, 0, -1]], jnp.float32), jnp.zeros(3)))
    poses = jnp.asarray(np.stack([_about_z(0, (0, -0.025, 0)), _about_z(0, (0, 0.025, 0)), across]))
    widths = jnp.asarray([0.07, 0.07, 0.1], jnp.float32)
    contacts = scan_contacts(labelled, poses, widths, BARE)
    assert np.asarray(contacts.found).all()
    w = SCAN_PART_WEIGHT
    on0 = np.asarray(scan_part_term(labelled, contacts, jnp.int32(0), BARE))
    on1 = np.asarray(scan_part_term(labelled, contacts, jnp.int32(1), BARE))
    np.testing.assert_allclose(on0[:2], [0.0, -w], atol=1e-5)
    np.testing.assert_allclose(on1[:2], [-w, 0.0], atol=1e-5)
    # Closing along y: one pad on each half, half the weight off for either part.
    np.testing.assert_allclose([on0[2], on1[2]], [-w / 2, -w / 2], atol=1e-5)
    # The contacts' friction-cone term is scan_contact_term's.
    np.testing.assert_allclose(np.asarray(contacts.term), np.asarray(scan_contact_term(labelled, poses, widths, BARE)))
    np.testing.assert_array_equal(np.asarray(scan_part_term(slab, contacts, jnp.int32(1), BARE)), 0.0)
    refused = labelled._replace(valid=jnp.zeros_like(slab.valid))
    np.testing.assert_array_equal(
        np.asarray(scan_part_term(refused, scan_contacts(refused, poses, widths, BARE), jnp.int32(1), BARE)), 0.0)
    # A finger that meets nothing counts as off the part.
    beside = jnp.asarray(_about_z(0, (0.0, 0.07, 0.0))[None])
    missed = scan_part_term(labelled, scan_contacts(labelled, beside, widths[:1], BARE), jnp.int32(1), BARE)
    np.testing.assert_allclose(np.asarray(missed), [-w], atol=1e-5)


def test_unseen_scan_samples_take_the_parts_of_the_nearest_seen_sample():
    from vimex_jax.fields import PartSet, part_softmax, scan_sample_parts
    from vimex_jax.geometry.register import ShapeModel

    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (2000, 3)).astype(np.float32)
    means = np.eye(2, 4, dtype=np.float32)
    desc = np.where((pts[:, 0] < 0)[:, None], means[0], means[1]).astype(np.float32)
    seen = rng.random(2000) < 0.5
    desc[~seen] = 0.0
    model = ShapeModel(jnp.asarray(pts), jnp.zeros((2000, 3)), jnp.ones(2000), jnp.ones(2000, bool))
    parts = PartSet(jnp.asarray(means), jnp.zeros(2), jnp.ones(2, bool))
    prob = np.asarray(scan_sample_parts(model, jnp.asarray(desc), jnp.asarray(seen), parts, jnp.float32(0.0), chunk=64))
    assert prob.shape == (2, 2000)
    direct = np.asarray(part_softmax(jnp.asarray(desc) @ parts.means.T, parts, jnp.float32(0.0))).T
    np.testing.assert_allclose(prob[:, seen], direct[:, seen], rtol=1e-6)
    # Each unseen sample copies its nearest seen neighbour (away from the seam: the same side).
    d2 = np.sum((pts[~seen][:, None] - pts[seen][None]) ** 2, axis=-1)
    np.testing.assert_allclose(prob[:, ~seen], direct[:, seen][:, np.argmin(d2, axis=1)], rtol=1e-6)
    far = np.abs(pts[:, 0]) > 0.02
    assert np.all((prob[0] > prob[1])[far] == (pts[:, 0] < 0)[far])
    # Nothing seen: every sample keeps its own (uniform) softmax.
    none = np.asarray(scan_sample_parts(model, jnp.zeros((2000, 4)), jnp.zeros(2000, bool), parts, jnp.float32(0.0)))
    np.testing.assert_allclose(none, 1.0 / 3.0, rtol=1e-6)


def test_a_pad_in_a_concave_wall_touches_with_its_corners_and_on_a_convex_one_lies_flat():
    """A rim pinch on a cup's wall (inner radius 27 mm, outer 33 mm, turned in 0.5° facets).
    The pad inside the cup touches the concave wall first with its corners; its contact is the
    squarest sample within ``depth`` behind them, at the lateral offset where the wall has
    receded by ``depth``: 18.7° off square for the 2 cm pad. The pad outside lies flat on the
    convex wall. The scan's term charges the inner pad's angle past a 15° cone."""
    cup = lathe([(0, 0), (0.033, 0), (0.033, 0.115), (0.027, 0.115), (0.027, 0.008), (0, 0.008)], segments=720)
    m = shape_model((cup.vertices, cup.triangles), 30000)
    surface = posed_surface(jnp.asarray(m.points), jnp.asarray(m.normals), jnp.asarray(m.valid), jnp.eye(4),
                            jnp.bool_(True))
    # Closing outward along -x, approaching from above, the pads' middles on the wall's mid-line.
    rot = np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]], np.float32)
    pose = jnp.asarray(se3.pose(jnp.asarray(rot), jnp.asarray([-0.030, 0.0, 0.115 - 0.015])))
    width, depth, r = jnp.float32(0.02), 0.0005, 0.027

    def concave_angle(corner):
        y = np.sqrt(r**2 - (np.sqrt(r**2 - corner**2) + depth) ** 2)
        return np.degrees(np.arcsin(y / r))

    found, cos = pad_contacts(surface, pose, width, GRIPPER, depth)
    found_m, cos_m = pad_contacts(surface, pose, width, GRIPPER, depth, PAD_MARGIN)  # the scan term's pad
    assert np.asarray(found).all() and np.asarray(found_m).all()
    planned = np.degrees(np.arccos(np.clip(np.asarray(cos), -1, 1)))
    np.testing.assert_allclose(planned[0], concave_angle(0.010), atol=1.5)
    assert planned[1] < 3.0
    # Past a 15° cone (μ = 0.27) the inner pad is outside, the outer one inside.
    config = replace_path(BARE, "friction", 0.27)
    limit = np.cos(np.arctan(0.27))
    term = float(_cone_term(surface, pose[None], width[None], config)[0])
    np.testing.assert_allclose(term, -CONE_WEIGHT * (limit - float(cos_m[0])) / ALIGN_TEMPERATURE, rtol=1e-3)
    assert np.degrees(np.arccos(float(cos_m[0]))) > 15.0 and float(cos_m[1]) >= limit
    assert term < -1.0


def test_the_solid_center_is_the_volume_centroid_and_moves_with_the_fit():
    """A 10 × 2 × 2 cm bar beside a 4 cm cube, one scan of two closed parts: its centre of mass
    is the volume-weighted mean of theirs, 8 mm from the area centroid; a stretched and moved
    fit carries it to ``R (s ⊙ c) + t``."""
    from vimex_jax.grasp.contacts import solid_center

    bar = o3d.geometry.TriangleMesh.create_box(0.10, 0.02, 0.02)
    cube = o3d.geometry.TriangleMesh.create_box(0.04, 0.04, 0.04).translate((0.12, 0.0, 0.0))
    m = shape_model(bar + cube, 20000)
    volumes = np.array([0.10 * 0.02 * 0.02, 0.04**3])
    expected = (volumes[0] * np.array([0.05, 0.01, 0.01]) + volumes[1] * np.array([0.14, 0.02, 0.02])) / volumes.sum()
    args = [jnp.asarray(a) for a in (m.points, m.normals, m.areas, m.valid)]
    center = np.asarray(solid_center(*args))
    np.testing.assert_allclose(center, expected, atol=1.5e-3)
    area_centroid = np.average(m.points, axis=0, weights=m.areas)
    assert np.linalg.norm(area_centroid - expected) > 5e-3
    pose, scale = _about_z(30, (0.1, -0.2, 0.6)), jnp.asarray([1.2, 0.9, 1.1])
    placed = posed_surface(args[0], args[1], args[3], jnp.asarray(pose), jnp.bool_(True), scale, areas=args[2])
    np.testing.assert_allclose(np.asarray(placed.center), pose[:3, :3] @ (center * np.asarray(scale)) + pose[:3, 3],
                               atol=1e-5)
    assert posed_surface(args[0], args[1], args[3], jnp.asarray(pose), jnp.bool_(True)).center is None


def test_the_lever_term_weighs_gravity_s_torque_against_what_the_pads_resist():
    """A 30 cm bar along y, 2 cm square, standing on the plane z = -1 cm. Pinched across x at
    its middle gravity has no torque. 10 cm out along it the weight's 10 cm lever twists the
    bar about the closing axis, which only the patches' torsion resists: ``0.1 / (4/3 μ a)``.
    Closed along the vertical there, the torque is about the approach's normal (the pad's y),
    which the pads resist by pressure along their 2 cm patches and friction across the 2 cm
    gap: ``0.1 / (e_y + μ g + PAD_MARGIN)``, a smaller charge. No plane or no centre: none."""
    from vimex_jax.grasp.contacts import lever_term, scan_contacts

    box = o3d.geometry.TriangleMesh.create_box(0.02, 0.30, 0.02).translate((-0.01, -0.15, -0.01))
    m = shape_model(box, 20000)
    bar = posed_surface(jnp.asarray(m.points), jnp.asarray(m.normals), jnp.asarray(m.valid), jnp.eye(4),
                        jnp.bool_(True), areas=jnp.asarray(m.areas))
    vertical = np.eye(4, dtype=np.float32)
    vertical[:3, :3] = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]  # closing axis (x) along z, approach along -x
    vertical[:3, 3] = (0.0, 0.1, 0.0)
    poses = jnp.asarray(np.stack([_about_z(0), _about_z(0, (0, 0.1, 0)), vertical]))
    widths = jnp.full((3,), 0.06, jnp.float32)
    config = BARE
    contacts = scan_contacts(bar, poses, widths, config)
    assert np.asarray(contacts.found).all()
    # The patches: the pad's width (and margins) across, the bar's 2 cm along the other axis.
    span = np.asarray(contacts.span)
    np.testing.assert_allclose(span[:2, :, 0], 0.02 + 2 * PAD_MARGIN, atol=0.003)
    np.testing.assert_allclose(span[:2, :, 1], 0.02, atol=0.003)
    np.testing.assert_allclose(np.asarray(contacts.gap), 0.02, atol=0.002)
    plane = jnp.asarray([0.0, 0.0, 1.0, 0.01])
    term = np.asarray(lever_term(bar, contacts, poses, plane, config))
    mu, margin = config.friction, PAD_MARGIN
    e = span.mean(axis=1)
    a = 0.5 * np.sqrt(e[1, 0] * e[1, 1])
    twist = -LEVER_WEIGHT * 0.1 / (4.0 / 3.0 * mu * a)
    tip = -LEVER_WEIGHT * 0.1 / (e[2, 0] + mu * float(contacts.gap[2]) + margin)
    np.testing.assert_allclose(term, [0.0, twist, tip], rtol=0.05, atol=0.3 * LEVER_WEIGHT / 2.0)
    assert twist < 4 * tip < 0  # twisting about the closing axis costs far more
    # "Up" is the plane's normal whatever its length; the sign of the torque does not matter.
    np.testing.assert_allclose(np.asarray(lever_term(bar, contacts, poses, 3 * plane, config)), term, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(lever_term(bar, contacts, poses, -plane, config)), term, rtol=1e-5)
    assert not np.asarray(lever_term(bar, contacts, poses, None, config)).any()
    assert not np.asarray(lever_term(bar._replace(center=None), contacts, poses, plane, config)).any()