"""Grasps carried by a registered scan (vimex_jax.grasp.carried): sampled on the scan, posed by the fit."""

import jax
import jax.numpy as jnp
import numpy as np
import open3d as o3d
import pytest

from vimex_jax.errors import InputError
from vimex_jax.geometry import se3
from vimex_jax.grasp import GraspConfig
from vimex_jax.grasp.carried import (
    CarriedGrasps,
    antipodal_candidates,
    antipodal_pairs,
    posed_grasps,
)
from vimex_jax.memory import shape_model


@pytest.fixture(scope="module")
def box():
    """A 4 × 6 × 10 cm box's surface, 8192 samples."""
    return shape_model(o3d.geometry.TriangleMesh.create_box(0.04, 0.06, 0.10), 8192)


def test_antipodal_pairs_join_opposite_faces_within_the_width(box):
    i, j = antipodal_pairs(box.points, box.normals, box.valid, 0.4, 0.12)
    assert len(i) > 0.6 * len(box.valid)  # most samples have a partner across the box
    widths = np.linalg.norm(box.points[j] - box.points[i], axis=1)
    # The rays lean within half the cone: the spans run between opposite faces, a little slanted.
    across = np.sum((box.points[j] - box.points[i]) * -box.normals[i], 1)
    np.testing.assert_allclose(np.unique(np.round(across.astype(np.float64), 3)), [0.04, 0.06, 0.10])
    assert np.all(widths <= across / np.cos(0.5 * np.arctan(0.4)) + 0.003)
    np.testing.assert_allclose(np.sum(box.normals[i] * box.normals[j], 1), -1.0, atol=1e-5)
    axis = (box.points[j] - box.points[i]) / widths[:, None]
    assert np.all(np.sum(axis * -box.normals[i], 1) >= np.cos(np.arctan(0.4)))
    # Too narrow a gripper keeps only the thinner spans; a cone of 0 keeps only exact pairs.
    i7, j7 = antipodal_pairs(box.points, box.normals, box.valid, 0.4, 0.07)
    assert np.linalg.norm(box.points[j7] - box.points[i7], axis=1).max() < 0.07 and len(i7) < len(i)
    # A sample the mask drops is never a contact.
    valid = box.valid.copy()
    valid[::2] = False
    ih, jh = antipodal_pairs(box.points, box.normals, valid, 0.4, 0.12)
    assert valid[ih].all() and valid[jh].all()


def test_candidates_have_a_share_per_labelled_part_and_are_reproducible(box):
    # "tip": the top 2 cm of the box, about a fifth of its surface.
    tip = (box.points[:, 2] > 0.08).astype(np.float32)
    c = antipodal_candidates(box.points, box.normals, box.valid, 600, part_prob=tip[None])
    assert c.contacts.shape == (600, 2, 3) and c.valid.all()
    on_tip = np.all(c.contacts[:, :, 2] > 0.08 - 1e-6, axis=1)
    assert on_tip.sum() >= 300  # half are drawn among the tip's pairs, some more by chance
    plain = antipodal_candidates(box.points, box.normals, box.valid, 600)
    assert np.all(plain.contacts[:, :, 2] > 0.08 - 1e-6, axis=1).sum() < 250
    axis = c.contacts[:, 1] - c.contacts[:, 0]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(c.approach, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.sum(c.approach * axis, 1), 0.0, atol=1e-5)
    again = antipodal_candidates(box.points, box.normals, box.valid, 600, part_prob=tip[None])
    for a, b in zip(c, again):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(InputError, match="count"):
        antipodal_candidates(box.points, box.normals, box.valid, 0)
    # A scan without antipodal pairs (a single sample) has no candidate.
    assert len(antipodal_candidates(box.points[:1], box.normals[:1], box.valid[:1]).valid) == 0


def test_posed_grasps_follow_the_stretched_fit(box):
    c = antipodal_candidates(box.points, box.normals, box.valid, 64, seed=3)
    config = GraspConfig()
    grip = config.gripper
    rot = np.asarray(se3.rotation_about_axis(jnp.asarray([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]), 1.1))
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3], pose[:3, 3] = rot, (0.1, -0.05, 0.7)
    scale = np.asarray([1.1, 0.9, 1.05], np.float32)
    samples, real = posed_grasps(jax.tree.map(jnp.asarray, c), jnp.asarray(pose), jnp.asarray(scale), jnp.bool_(True),
                                 config)
    g = np.asarray(samples.pose)
    placed = np.einsum("ij,gkj->gki", rot, c.contacts * scale) + pose[:3, 3]
    np.testing.assert_allclose(np.asarray(samples.contact), placed[:, 0], atol=1e-5)
    span = np.linalg.norm(placed[:, 1] - placed[:, 0], axis=1)
    np.testing.assert_allclose(g[:, :3, 0], (placed[:, 1] - placed[:, 0]) / span[:, None], atol=1e-5)
    np.testing.assert_allclose(np.einsum("gij,gik->gjk", g[:, :3, :3], g[:, :3, :3]), np.broadcast_to(np.eye(3), (64, 3, 3)),
                               atol=1e-5)
    assert np.all(np.linalg.det(g[:, :3, :3]) > 0.99)
    # The contacts' midpoint lies on the gripper's z axis near the fingertips.
    mid = 0.5 * (placed[:, 0] + placed[:, 1])
    local = np.einsum("gji,gj->gi", g[:, :3, :3], mid - g[:, :3, 3])
    np.testing.assert_allclose(local[:, :2], 0.0, atol=1e-5)
    np.testing.assert_allclose(local[:, 2], grip.tip_extent - 0.1 * grip.finger_length, atol=1e-5)
    np.testing.assert_allclose(np.asarray(samples.width), np.minimum(span + config.clearance, grip.max_opening), atol=1e-6)
    # Spans the gripper cannot open around are not real; a refused fit has none.
    fits = span + 0.25 * config.clearance <= grip.max_opening
    assert 0 < fits.sum() < 64
    np.testing.assert_array_equal(np.asarray(real), fits)
    _, none = posed_grasps(jax.tree.map(jnp.asarray, c), jnp.asarray(pose), jnp.asarray(scale), jnp.bool_(False), config)
    assert not np.asarray(none).any()


def test_a_scans_candidates_are_saved_with_it_and_follow_its_labels(tmp_path, box):
    from vimex_jax.task import TaskCapacity, TaskDescription

    t = TaskDescription({"name": "test", "dim": 8, "grid": [2, 2]})
    t.add_object("box")
    t.set_shape("box", box, grasp_candidates=128)
    grasps = t.objects["box"].scan.grasps
    assert len(grasps.valid) == 128 and grasps.valid.all()
    back = TaskDescription.load(t.save(tmp_path / "box.task"))
    for a, b in zip(grasps, back.objects["box"].scan.grasps):
        np.testing.assert_array_equal(a, b)
    # Padded for the engine; a smaller capacity keeps the leading ones (a random sample).
    padded = t.arrays(TaskCapacity(grasps=200)).scan.grasps
    assert padded.valid.shape == (1, 200) and padded.valid[0, :128].all() and not padded.valid[0, 128:].any()
    cut = t.arrays(TaskCapacity(grasps=32)).scan.grasps
    np.testing.assert_array_equal(cut.contacts[0], grasps.contacts[:32])


def test_carried_grasps_are_ranked_on_the_posed_scan(box):
    """The box's candidates posed 60 cm in front of the camera, standing on a table plane: every
    particle is of routine CARRIED; the admissible ones leave the scan outside the gripper and
    the gripper above the table on its way in; the best closes with both pads inside the
    friction cone. A table point in the way, or a refused fit, leaves none."""
    from vimex_jax.grasp import CARRIED, carried_grasps_all_parts
    from vimex_jax.grasp.contacts import pad_contacts, posed_surface, scan_contacts
    from vimex_jax.grasp.gripper import gripper_points
    from test_grasp import box_field  # any valid field: the carried weight does not read it

    config = GraspConfig(num_particles=256, top_k=4)
    c = jax.tree.map(jnp.asarray, antipodal_candidates(box.points, box.normals, box.valid, 256, seed=1))
    pose = jnp.asarray(np.array([[1, 0, 0, -0.02], [0, 0, 1, -0.03], [0, -1, 0, 0.6], [0, 0, 0, 1]], np.float32))
    # Camera y points down: the box's base (model z = 0) sits on the table plane y = 0.03.
    table = jnp.asarray([0.0, -1.0, 0.0, 0.03])
    surface = posed_surface(jnp.asarray(box.points), jnp.asarray(box.normals), jnp.asarray(box.valid), pose,
                            jnp.bool_(True), areas=jnp.asarray(box.areas))
    samples, real = posed_grasps(c, pose, None, jnp.bool_(True), config)
    field = box_field(8)
    none = jnp.zeros((1, 3)), jnp.zeros((1,), bool)
    g = carried_grasps_all_parts(field, *none, samples, real, config, table, surface)
    assert np.all(np.asarray(g.routine) == CARRIED)
    ok = np.isfinite(np.asarray(g.log_weight[0]))
    assert 0 < ok.sum() < 256
    pierced = np.asarray(scan_contacts(surface, samples.pose, samples.width, config).pierced)
    assert not pierced[ok].any()
    for i in np.flatnonzero(ok):
        pts = gripper_points(config.gripper, samples.width[i]) @ np.asarray(samples.pose[i, :3, :3]).T + np.asarray(samples.pose[i, :3, 3])
        assert np.all(pts @ np.asarray(table[:3]) + 0.03 >= config.support_clearance - 1e-6)
    best = int(g.best[0, 0])
    found, cos = pad_contacts(surface, samples.pose[best], samples.width[best], config.gripper, 0.0005)
    assert np.asarray(found).all() and np.all(np.asarray(cos) >= np.cos(np.arctan(config.friction)) - 1e-3)
    # Weighing only the first 16 admissible candidates on the scan: the same weights, up to
    # the normalisation over the particles kept.
    admissible = np.flatnonzero(np.isfinite(np.asarray(
        carried_grasps_all_parts(field, *none, samples, real, config, table, None).log_weight[0])))
    first = carried_grasps_all_parts(field, *none, samples, real, config, table, surface, weighed=16)
    assert first.log_weight.shape == (1, 16)
    np.testing.assert_allclose(np.asarray(first.pose[0]), np.asarray(samples.pose)[admissible[:16]])
    kept = np.asarray(first.log_weight[0])
    full = np.asarray(g.log_weight[0])[admissible[:16]]
    assert np.array_equal(np.isfinite(kept), np.isfinite(full)) and np.isfinite(kept).sum() > 2
    shift = kept[np.isfinite(kept)] - full[np.isfinite(full)]
    np.testing.assert_allclose(shift, shift[0], atol=1e-4)
    with pytest.raises(InputError, match="weighed"):
        carried_grasps_all_parts(field, *none, samples, real, config, table, surface, weighed=2)
    # A wall of seen points around the box, or a refused fit: nothing is admissible.
    ring = np.asarray(surface.points)[np.asarray(surface.valid)][::8]
    wall = jnp.asarray(np.concatenate([ring + d for d in np.eye(3, dtype=np.float32) * 0.01]))
    blocked = carried_grasps_all_parts(field, wall, jnp.ones(len(wall), bool), samples, real, config, table, surface)
    assert np.isfinite(np.asarray(blocked.log_weight)).sum() < ok.sum()
    _, refused = posed_grasps(c, pose, None, jnp.bool_(False), config)
    g = carried_grasps_all_parts(field, *none, samples, refused, config, table, surface)
    assert not np.isfinite(np.asarray(g.log_weight)).any()


def test_the_approach_is_judged_above_the_table_by_the_boxes_corners():
    """carried_geometry reads the gripper boxes' corners at the grasp and a finger's length back;
    it refuses exactly the poses that some point of the gripper's sample lattice, anywhere along
    the approach, puts below the table's clearance."""
    from vimex_jax.grasp.carried import carried_geometry
    from vimex_jax.grasp.gripper import gripper_points
    from vimex_jax.grasp.terms import GraspContext, GraspSample, SceneCollision
    from test_grasp import box_field

    config = GraspConfig()
    grip = config.gripper
    rng = np.random.default_rng(4)
    n = 400
    axes = rng.normal(size=(n, 3))
    poses = np.array(jax.vmap(lambda a, t: se3.pose(se3.rotation_about_axis(a, t),
                                                       jnp.zeros(3)))(jnp.asarray(axes), jnp.asarray(rng.uniform(0, np.pi, n))))
    poses[:, :3, 3] = rng.uniform([-0.05, -0.05, 0.5], [0.05, 0.15, 0.7], size=(n, 3))
    widths = rng.uniform(0.0, grip.max_opening, n).astype(np.float32)
    table = jnp.asarray([0.0, -1.0, 0.0, 0.1])
    scene = SceneCollision(jnp.zeros((1, 3)), jnp.zeros((1,), bool), table)
    context = GraspContext(scene, jnp.int32(0), config)
    samples = GraspSample(jnp.asarray(poses, jnp.float32), jnp.asarray(widths), jnp.zeros((n, 3)))
    got = np.isfinite(np.asarray(jax.vmap(carried_geometry, in_axes=(None, 0))(context, samples)))
    want = np.empty(n, bool)
    for i in range(n):
        local = np.asarray(gripper_points(grip, widths[i]))
        path = np.concatenate([local - [0.0, 0.0, f * grip.finger_length] for f in np.linspace(0.0, 1.0, 11)])
        world = path @ poses[i, :3, :3].T + poses[i, :3, 3]
        want[i] = np.all(world @ np.asarray(table[:3]) + 0.1 >= config.support_clearance)
    assert 50 < want.sum() < n - 50  # both kinds among the poses
    np.testing.assert_array_equal(got, want)


def test_padded_particles_keep_the_scans_grasps_and_weigh_the_rest_minus_inf():
    from vimex_jax.engine.stages import pad_particles
    from vimex_jax.grasp import CARRIED, GraspParticles

    n, parts = 5, 2
    g = GraspParticles(jnp.broadcast_to(2 * jnp.eye(4), (parts, n, 4, 4)), jnp.ones((parts, n)),
                       jnp.ones((parts, n, 3)), jnp.log(jnp.full((parts, n), 0.2)), jnp.full((parts, n), CARRIED),
                       jnp.broadcast_to(jnp.arange(parts)[:, None], (parts, n)), jnp.zeros((parts, 3), jnp.int32))
    p = pad_particles(g, 8)
    assert p.log_weight.shape == (parts, 8) and p.pose.shape == (parts, 8, 4, 4)
    np.testing.assert_array_equal(np.asarray(p.log_weight[:, :n]), np.asarray(g.log_weight))
    assert np.all(np.isneginf(np.asarray(p.log_weight[:, n:])))
    np.testing.assert_array_equal(np.asarray(p.part), [[0] * 8, [1] * 8])
    assert np.all(np.asarray(p.routine) == CARRIED) and np.array_equal(np.asarray(p.best), np.asarray(g.best))
    assert pad_particles(g, n) is g
