"""The MuJoCo physics referee on grasps whose outcome is known in advance."""

import dataclasses
import sys

import mujoco
import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.grasp.gripper import GripperConfig
from vimex_jax.sim import pieces as P
from vimex_jax.sim import render, scenes
from vimex_jax.sim.objects import PartStyle
from vimex_jax.sim.physics import PhysicsReferee

RED = PartStyle((0.8, 0.2, 0.2), (0.6, 0.1, 0.1))
BLUE = PartStyle((0.2, 0.3, 0.8), (0.1, 0.1, 0.5))
CAMERA = scenes.look_at([0.6, 0.1, 0.5], [0.0, 0.0, 0.05])
SMALL = render.default_intrinsics(160, 120, 150)


def box(half, mass, name="box"):
    """A one-part box of half-extents ``half`` (m) and ``mass`` (kg), resting on z = 0."""
    hx, hy, hz = half
    piece = P.Piece("box", (hx, hy, hz), np.eye(4), 0)
    return P.from_pieces("box", name, ("body",), (RED,), [piece], mass / (8 * hx * hy * hz))


def mug_like():
    """A 5 × 5 × 6 cm body (part 0) with a 5 × 2 × 2 cm handle (part 1) along +x at mid-height,
    and a cylindrical knob (part 0) on top so that a mesh piece is simulated too."""
    pieces = [
        P.Piece("box", (0.025, 0.025, 0.03), np.eye(4), 0),
        P.Piece("box", (0.025, 0.01, 0.01), P.translation(0.05, 0.0, 0.0), 1),
        P.Piece("cylinder", (0.01, 0.005), P.translation(0.0, 0.0, 0.035), 0),
    ]
    return P.from_pieces("mug", "mug_like", ("body", "handle"), (RED, BLUE), pieces, 800.0)


def scene_of(objects, positions):
    poses = np.stack([scenes.yaw_pose(0.0, x, y) for x, y in positions])
    return scenes.compose_scene(objects, poses, CAMERA, SMALL)


def top_down(x, y, z, yaw=0.0):
    """Camera-frame pose of a gripper at world (x, y, z) approaching straight down; the closing
    axis is world x turned by ``yaw`` about the vertical."""
    c, s = np.cos(yaw), np.sin(yaw)
    world = np.eye(4)
    world[:3, :3] = [[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]
    world[:3, 3] = x, y, z
    return CAMERA @ world


@pytest.fixture(scope="module")
def tall_box():
    """A 4 × 4 × 10 cm, 0.2 kg box standing at the origin, and its referee."""
    scene = scene_of([box((0.02, 0.02, 0.05), 0.2)], [(0.0, 0.0)])
    return scene, PhysicsReferee(scene)


PINCH = top_down(0.0, 0.0, 0.08)  # the tall box across its 4 cm side, pads at 7-10 cm height


@pytest.mark.parametrize("preset", ["default", "robotiq_2f85", "franka_hand"])
def test_easy_box_is_lifted_by_every_preset(tall_box, preset):
    scene, default = tall_box
    gripper = {"default": GripperConfig(), "robotiq_2f85": GripperConfig.robotiq_2f85(),
               "franka_hand": GripperConfig.franka_hand()}[preset]
    referee = default if preset == "default" else PhysicsReferee(scene, gripper)
    v = referee.evaluate_one(PINCH, 0.08, 0, "body")
    assert v.success and v.lifted and v.held and v.on_part and not v.start_collision, v
    assert v.reason == ""
    assert v.finger_objects.tolist() == [0, 0] and v.finger_parts.tolist() == [0, 0]
    # Each stalled finger presses with the gripper's grip force, whatever the preset's.
    assert np.allclose(v.grip_forces, gripper.grip_force, rtol=0.01), v.grip_forces
    # The fingers stop on the 4 cm faces (pads sink well under a millimetre) and the box rises
    # with the hand's 15 cm lift, slipping less than 5 mm through lift, hold and shake.
    assert abs(v.closed_width - 0.04) < 1e-3
    assert 0.145 < v.height_change < 0.151


def test_model_is_the_rendered_solid():
    obj = mug_like()
    scene = scene_of([obj], [(0.05, -0.02)])
    referee = PhysicsReferee(scene)
    m, body = referee.model, int(referee._bodies[0])
    assert m.body_mass[body] == pytest.approx(P.mass(obj), rel=1e-6)
    placed = scene.objects[0].object_to_world
    world_com = placed[:3, :3] @ P.center_of_mass(obj) + placed[:3, 3]
    assert np.allclose(referee._settled.xipos[body], world_com, atol=2e-4)  # after settling, at rest
    assert not referee.settle.fell[0] and referee.settle.shift[0] < 1e-3
    # The cylinder's mesh geom, placed in the world, has exactly the rendered cylinder's vertices.
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "obj0_2")
    mesh = m.geom_dataid[gid]
    local = m.mesh_vert[m.mesh_vertadr[mesh]: m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    simulated = local @ d.geom_xmat[gid].reshape(3, 3).T + d.geom_xpos[gid]
    rendered = P.piece_mesh(obj.pieces[2]).vertices @ placed[:3, :3].T + placed[:3, 3]
    assert len(simulated) == len(rendered) == 2 * P.SEGMENTS
    gap = np.linalg.norm(simulated[:, None] - rendered[None], axis=-1).min(1)
    assert gap.max() < 1e-6


def test_box_wider_than_the_opening_is_not_lifted():
    # A 10 × 4 × 4 cm box lying, the 8 cm gripper asked to pinch it across its 10 cm: the
    # fingertips land on its top and the lift leaves it on the table.
    scene = scene_of([box((0.05, 0.02, 0.02), 0.2)], [(0.0, 0.0)])
    v = PhysicsReferee(scene).evaluate_one(top_down(0.0, 0.0, 0.02), 0.08, 0, 0)
    assert not v.success and not v.lifted and not v.start_collision
    assert v.reason == "slipped"
    assert abs(v.height_change) < 0.01


def test_grasp_in_the_air_touches_nothing(tall_box):
    _, referee = tall_box
    v = referee.evaluate_one(top_down(0.15, 0.0, 0.08), 0.08, 0, 0)
    assert not v.success and v.reason == "no contact"
    assert v.finger_objects.tolist() == [-1, -1] and v.finger_parts.tolist() == [-1, -1]
    assert abs(v.closed_width) < 1e-3  # the fingers closed all the way
    assert v.grip_forces.tolist() == [0.0, 0.0]
    assert abs(v.height_change) < 1e-4


def test_one_finger_on_the_target():
    # Two 2 cm-wide boxes side by side with a 1 cm gap; the gripper centred on the gap meets the
    # target (object 0) with its -x finger only and the neighbour with its +x finger (an offset
    # alone is not enough: the coupled fingers push a lone light box to the centre, see below).
    scene = scene_of([box((0.01, 0.02, 0.05), 0.1, "a"), box((0.01, 0.02, 0.05), 0.1, "b")],
                     [(-0.015, 0.0), (0.015, 0.0)])
    v = PhysicsReferee(scene).evaluate_one(top_down(0.0, 0.0, 0.08), 0.08, 0, 0)
    assert not v.success and not v.on_part and v.reason == "one finger"
    assert v.finger_objects.tolist() == [0, 1]


def test_off_centre_pinch_centres_a_light_box(tall_box):
    # The fingers are coupled: the near one pushes the box 1.5 cm until the far one meets it.
    _, referee = tall_box
    v = referee.evaluate_one(top_down(0.015, 0.0, 0.08), 0.08, 0, 0)
    assert v.success and v.finger_objects.tolist() == [0, 0], v


def test_start_pose_that_intersects_is_a_start_collision(tall_box):
    _, referee = tall_box
    poses = np.stack([
        top_down(0.0, 0.0, 0.0),  # 5 cm back from here the palm still sits inside the box
        top_down(0.15, 0.0, -0.06),  # the start pose reaches below the table
        PINCH,
    ])
    v = referee.evaluate(poses, np.full(3, 0.08), 0, 0)
    assert v.start_collision.tolist() == [True, True, False]
    assert v.reason.tolist() == ["start collision", "start collision", ""]
    assert v.success.tolist() == [False, False, True]
    assert v.height_change[:2].tolist() == [0.0, 0.0]


def test_heavy_object_slips_with_little_friction():
    scene = scene_of([box((0.02, 0.02, 0.05), 1.0)], [(0.0, 0.0)])
    # 2 fingers × 30 N × μ 0.05 = 3 N of friction against 9.8 N of weight; with μ 0.4, 24 N holds it.
    slick = PhysicsReferee(scene, mu=0.05).evaluate_one(PINCH, 0.08, 0, 0)
    assert not slick.success and slick.on_part and slick.reason == "slipped"
    assert slick.height_change < 0.02
    grippy = PhysicsReferee(scene, mu=0.4).evaluate_one(PINCH, 0.08, 0, 0)
    assert grippy.success, grippy


def test_the_asked_part_decides():
    scene = scene_of([mug_like()], [(0.0, 0.0)])
    referee = PhysicsReferee(scene)
    body = top_down(0.0, 0.0, 0.04, yaw=np.pi / 2)  # across the 5 cm body, closing along world y
    handle = top_down(0.055, 0.0, 0.03, yaw=np.pi / 2)  # across the 2 cm handle
    v = referee.evaluate(np.stack([body, handle]), np.array([0.08, 0.06]), 0, "handle")
    assert v.reason.tolist() == ["off part", ""]
    assert v.on_part.tolist() == [False, True] and v.success.tolist() == [False, True]
    assert v.finger_parts.tolist() == [[0, 0], [1, 1]]
    assert v.lifted[1] and v.held[1]
    assert referee.evaluate_one(body, 0.08, 0, "body").success


def test_same_grasp_same_verdict(tall_box):
    _, referee = tall_box
    poses = np.stack([PINCH, top_down(0.005, 0.003, 0.075, yaw=0.3), PINCH])
    first = referee.evaluate(poses, np.array([0.08, 0.07, 0.08]), 0, 0)
    again = referee.evaluate(poses, np.array([0.08, 0.07, 0.08]), 0, 0)
    for a, b in zip(first, again):
        assert np.array_equal(a, b)
    assert first.height_change[0] == first.height_change[2]
    assert first.closed_width[0] == first.closed_width[2]


def test_object_that_falls_by_itself_is_reported():
    # A thin post with a long arm at its top: the centre of mass lies outside the footprint.
    pieces = [
        P.Piece("box", (0.005, 0.01, 0.05), np.eye(4), 0),
        P.Piece("box", (0.05, 0.01, 0.005), P.translation(0.05, 0.0, 0.045), 0),
    ]
    flag = P.from_pieces("test", "flag", ("body",), (RED,), pieces, 500.0)
    scene = scene_of([box((0.02, 0.02, 0.05), 0.2), flag], [(0.0, 0.0), (-0.2, 0.15)])
    report = PhysicsReferee(scene).settle
    assert report.fell.tolist() == [False, True]
    assert report.tilt[1] > np.deg2rad(15.0) and report.tilt[0] < 1e-3


def test_bad_input_is_named(tall_box):
    scene, referee = tall_box
    with pytest.raises(InputError, match="shape"):
        referee.evaluate(np.eye(3), [0.05], 0, 0)
    with pytest.raises(InputError, match="rotation"):
        referee.evaluate(np.diag([2.0, 1.0, 1.0, 1.0]), [0.05], 0, 0)
    with pytest.raises(InputError, match="widths"):
        referee.evaluate(PINCH, [-0.01], 0, 0)
    with pytest.raises(InputError, match="max_opening"):
        referee.evaluate(PINCH, [0.09], 0, 0)
    with pytest.raises(InputError, match="widths must have shape"):
        referee.evaluate(np.stack([PINCH, PINCH]), [0.05, 0.05, 0.05], 0, 0)
    with pytest.raises(InputError, match="no part 'handle'"):
        referee.evaluate(PINCH, [0.05], 0, "handle")
    with pytest.raises(InputError, match="part index 3"):
        referee.evaluate(PINCH, [0.05], 0, 3)
    with pytest.raises(InputError, match="object index 1"):
        referee.evaluate(PINCH, [0.05], 1, 0)
    with pytest.raises(InputError, match="mu"):
        PhysicsReferee(scene, mu=-0.1)
    bare = dataclasses.replace(scene.objects[0].object, pieces=())
    with pytest.raises(InputError, match="'box'.*convex pieces"):
        PhysicsReferee(scene_of([bare], [(0.0, 0.0)]))


def test_missing_mujoco_names_the_extra(tall_box, monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)  # import mujoco now raises ImportError
    with pytest.raises(ImportError, match=r'pip install -e "\.\[sim\]"'):
        PhysicsReferee(tall_box[0])
