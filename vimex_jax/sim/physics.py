r"""Physics referee: execute each grasp in MuJoCo and judge whether the object comes up held.

Where :mod:`~vimex_jax.sim.evaluate` judges a grasp by its geometry, this referee runs it: a
two-finger gripper approaches, closes with its grip force, lifts, holds and shakes, and the
verdict is what happened to the object. The model, built once per scene:

- the table is a fixed plane at world z = 0 (when ``scene.table``);
- every scene object is one free body whose geoms are its convex pieces
  (:attr:`SimObject.pieces <vimex_jax.sim.objects.SimObject>`): boxes as box primitives, every
  other piece as a mesh of :func:`~vimex_jax.sim.pieces.piece_points`, which MuJoCo takes as
  its convex hull, so the simulated solid is the rendered one; mass and centre of mass come from
  the pieces' volume and ``SimObject.density``;
- the gripper is the three boxes of :mod:`vimex_jax.grasp.gripper` (palm and two fingers, in
  the gripper frame: x closing, z approach). The hand hangs from a fixed frame set per grasp
  (the start pose) on three orthogonal slide joints along that frame's axes, each driven by a
  stiff position servo, so the hand translates without turning, as a stiff arm would, and has
  the true velocity that friction needs. The fingers slide on two joints coupled to move
  symmetrically (as a parallel gripper's linkage does), each limited to its half of the opening.
  Until the close the opening is locked at the planned width; then each finger is pushed by a
  motor with ``GripperConfig.grip_force`` against a joint damping of ``grip_force /
  close_speed`` (a DC motor's force-speed line): it closes at ``close_speed`` in free space
  and, once blocked, presses with exactly the grip force;
- gravity −z; the gripper's own weight is compensated; one friction coefficient μ for every
  surface.

Execution of one grasp (gripper→camera pose and opening width, as the engine outputs them):

1. the fingers open to the width; the gripper is placed ``approach_distance`` back along its
   approach axis (−z of the gripper frame); any penetration there between the gripper and an
   object or the table is a *start collision* and ends the run;
2. the objects were settled once when the referee was built (the gripper parked far away);
   :attr:`PhysicsReferee.settle` reports objects that moved or tipped by themselves;
3. the hand moves in along the approach (a minimum-jerk profile at ``approach_speed`` mean);
4. the fingers close until both stall (speed below ``stall_speed``) or ``close_timeout``;
5. the finger contacts are recorded: each finger's touched objects and parts; *on part* = both
   fingers touch the target and every finger contact with an object lies on the asked part;
6. the hand lifts ``lift_height`` (world +z), holds, then shakes along world x (±amplitude,
   frequency, duration) and rests;
7. success = lifted (the target's centre of mass ends at least ``lifted_height`` above where it
   started), held (both fingers still touch it) and on part.

The failure reason names the first failing step: "start collision", "no contact" (no finger
touches the target), "one finger", "off part", "slipped" (the target was not lifted by the end
of the hold), "dropped" (lifted, then lost in the shake or not held at the end); "" is success.

Contact model. Elliptic friction cones with condim 3 (sliding friction; a flat pad makes
several contact points, which resist twisting); ``impratio`` 10 makes friction stiffer than the
normal direction so that a held object does not creep; ``solref``'s time constant is two time
steps (the stiffest that is stable) with MuJoCo's default impedance ``solimp`` 0.95–0.99. The
fingers carry 0.5 kg of moving mass each (a geared drive's reflected inertia): much lighter
fingers make the soft contacts sink a millimetre under 100 N and let held objects creep down.
Finger touches are judged by distance (``touch_distance``), not by the contact list. Fixed time step,
``implicitfast`` integration (the finger damping is integrated implicitly); runs are
deterministic: every grasp starts from a copy of the settled state.

Host-side NumPy and MuJoCo (the ``sim`` extra, ``pip install -e ".[sim]"``); this is a
benchmark referee, not part of the compiled engine.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from jaxtyping import Bool, Float, Int

from vimex_jax.errors import InputError
from vimex_jax.grasp.gripper import GripperConfig
from vimex_jax.sim.pieces import piece_points
from vimex_jax.sim.render import check_grasps
from vimex_jax.sim.scenes import Scene

#: Failure reasons in the order of the execution steps ("" = success).
REASONS = ("", "start collision", "no contact", "one finger", "off part", "slipped", "dropped")

#: Part / object code of a finger that touched nothing, and of one that touched several.
NONE, SEVERAL = -1, -2
_DTYPES = (bool, bool, bool, bool, bool, np.int32, np.int32, np.float64, np.float64, np.float64, object)

# The hand's moving mass (kg, on each slide) and each finger's; their weight is compensated.
_HAND_MASS = 1.0
_FINGER_MASS = 0.5  # see "Contact model" above
# Position-servo stiffness of the hand slides (N/m), critically damped: a 10 N load moves the
# hand 0.5 mm; sqrt(k/m) * timestep stays far below the explicit stability limit of 2.
_HAND_KP = 2.0e4
# Where the gripper waits, far above the scene, while the objects settle.
_PARKED = np.array([0.0, 0.0, 100.0])


@dataclasses.dataclass(frozen=True)
class Execution:
    """How a grasp is executed; metres, seconds, metres per second.

    approach_distance: how far back along the approach axis the gripper starts.
    approach_speed:    mean speed of the approach (minimum-jerk profile, peak 1.875× the mean).
    pause_time:        still time between the approach and the close.
    close_speed:       finger closing speed before contact.
    close_timeout:     longest time the fingers may take to stall.
    stall_speed:       finger speed below which a finger counts as stalled.
    stall_time:        how long both fingers must stay stalled.
    lift_height, lift_time: the lift along world +z (minimum-jerk).
    hold_time:         the hold after the lift.
    shake_amplitude, shake_frequency, shake_time: the shake along world x (a sine).
    rest_time:         still time after the shake before the final check.
    lifted_height:     rise of the target's centre of mass that counts as lifted.
    settle_time:       how long the objects settle before any grasp.
    """

    approach_distance: float = 0.05
    approach_speed: float = 0.1
    pause_time: float = 0.1
    close_speed: float = 0.1
    close_timeout: float = 1.0
    stall_speed: float = 1e-3
    stall_time: float = 0.05
    lift_height: float = 0.15
    lift_time: float = 1.0
    hold_time: float = 1.0
    shake_amplitude: float = 0.02
    shake_frequency: float = 2.0
    shake_time: float = 1.0
    rest_time: float = 0.2
    lifted_height: float = 0.10
    settle_time: float = 0.3

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (np.isfinite(value) and value >= 0):
                raise InputError(f"Execution.{f.name} must be a finite number >= 0, got {value}")
        for name in ("approach_speed", "close_speed", "stall_speed", "lift_time"):
            if not getattr(self, name) > 0:
                raise InputError(f"Execution.{name} must be > 0, got {getattr(self, name)}")


class PhysicsVerdict(NamedTuple):
    """Verdicts for G grasps ((G,) arrays; scalars from :meth:`PhysicsReferee.evaluate_one`).

    success:         lifted & held & on_part.
    lifted:          the target's centre of mass ended ``lifted_height`` or more above its start.
    held:            both fingers touch the target at the end.
    on_part:         at closing, both fingers touch the target and every finger contact with an
                     object lies on the asked part.
    start_collision: the gripper penetrated an object or the table at the start pose.
    finger_objects:  (G, 2) scene object each finger (−x, +x) touched at closing; −1 none,
                     −2 several.
    finger_parts:    (G, 2) part of the target each finger touched at closing; −1 none, −2 several.
    grip_forces:     (G, 2) normal force (N) each finger pressed on the target with at closing.
    closed_width:    opening (m) between the finger faces when they stalled (the planned width
                     after a start collision).
    height_change:   the target's final centre-of-mass height minus its start (m).
    reason:          the first failing step (see :data:`REASONS`), "" for a success.
    """

    success: Bool[np.ndarray, " G"]
    lifted: Bool[np.ndarray, " G"]
    held: Bool[np.ndarray, " G"]
    on_part: Bool[np.ndarray, " G"]
    start_collision: Bool[np.ndarray, " G"]
    finger_objects: Int[np.ndarray, "G 2"]
    finger_parts: Int[np.ndarray, "G 2"]
    grip_forces: Float[np.ndarray, "G 2"]
    closed_width: Float[np.ndarray, " G"]
    height_change: Float[np.ndarray, " G"]
    reason: np.ndarray


class SettleReport(NamedTuple):
    """What the objects did by themselves before any grasp, per scene object (N,).

    shift: centre-of-mass displacement (m); tilt: rotation angle (radians);
    fell:  moved more than 1 cm or tipped more than 15° (the scene, not a grasp, is to blame).
    """

    shift: Float[np.ndarray, " N"]
    tilt: Float[np.ndarray, " N"]
    fell: Bool[np.ndarray, " N"]


def _import_mujoco():
    try:
        import mujoco
    except ImportError as err:
        raise ImportError('the physics referee needs MuJoCo: pip install -e ".[sim]"') from err
    return mujoco


def _numbers(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def _quat(mujoco, rot: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(rot, np.float64).ravel())
    return q


def _min_jerk(s: float) -> float:
    """Position fraction of a minimum-jerk move at time fraction ``s`` in [0, 1]."""
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def _model_xml(mujoco, scene: Scene, gripper: GripperConfig, mu: float, timestep: float, close_speed: float,
               solref: tuple[float, float], solimp: tuple[float, ...], impratio: float) -> str:
    """The scene and the gripper as MJCF (see the module docstring)."""
    g = gripper
    assets, bodies = [], []
    for i, placed in enumerate(scene.objects):
        obj = placed.object
        if not obj.pieces:
            raise InputError(
                f"scene object {i} ({obj.name!r}) is not made of convex pieces; the physics referee "
                "needs objects built with sim.pieces.from_pieces"
            )
        geoms = []
        for k, piece in enumerate(obj.pieces):
            name = f"obj{i}_{k}"
            if piece.kind == "box":
                geoms.append(
                    f'<geom name="{name}" type="box" size="{_numbers(piece.size)}" pos="{_numbers(piece.pose[:3, 3])}" '
                    f'quat="{_numbers(_quat(mujoco, piece.pose[:3, :3]))}" density="{obj.density:.9g}"/>'
                )
            else:
                local = piece_points(piece) @ piece.pose[:3, :3].T + piece.pose[:3, 3]
                assets.append(f'<mesh name="{name}" vertex="{_numbers(local)}"/>')
                geoms.append(f'<geom name="{name}" type="mesh" mesh="{name}" density="{obj.density:.9g}"/>')
        pose = placed.object_to_world
        bodies.append(
            f'<body name="obj{i}" pos="{_numbers(pose[:3, 3])}" quat="{_numbers(_quat(mujoco, pose[:3, :3]))}">'
            f'<freejoint/>{"".join(geoms)}</body>'
        )

    z_base = g.tip_extent - g.finger_length
    half_open = 0.5 * g.max_opening
    damping = g.grip_force / close_speed
    fingers = []
    for s, sign in enumerate((-1.0, 1.0)):
        fingers.append(
            f'<body name="finger{s}" pos="{sign * half_open:.9g} 0 0" gravcomp="1">'
            f'<inertial pos="0 0 0" mass="{_FINGER_MASS}" diaginertia="1e-5 1e-5 1e-5"/>'
            f'<joint name="finger{s}" type="slide" axis="{-sign:g} 0 0" range="0 {half_open:.9g}" '
            f'damping="{damping:.9g}"/><geom name="finger{s}" type="box" '
            f'pos="{_numbers([sign * 0.5 * g.finger_thickness, 0.0, z_base + 0.5 * g.finger_length])}" '
            f'size="{_numbers([0.5 * g.finger_thickness, 0.5 * g.finger_width, 0.5 * g.finger_length])}"/></body>'
        )
    palm = ""
    if min(g.palm_width, g.palm_height, g.palm_depth) > 0:
        palm = (
            f'<geom name="palm" type="box" pos="0 0 {z_base - 0.5 * g.palm_depth:.9g}" '
            f'size="{_numbers([0.5 * g.palm_width, 0.5 * g.palm_height, 0.5 * g.palm_depth])}"/>'
        )
    slides = "".join(f'<joint name="hand_{a}" type="slide" axis="{axis}"/>'
                     for a, axis in zip("xyz", ("1 0 0", "0 1 0", "0 0 1")))
    hand = (
        f'<body name="base" pos="{_numbers(_PARKED)}"><body name="hand" gravcomp="1">'
        f'<inertial pos="0 0 0" mass="{_HAND_MASS}" diaginertia="1e-3 1e-3 1e-3"/>{slides}{palm}{"".join(fingers)}'
        "</body></body>"
    )
    actuators = "".join(
        f'<position name="hand_{a}" joint="hand_{a}" kp="{_HAND_KP:.9g}" dampratio="1"/>' for a in "xyz"
    ) + "".join(
        f'<motor name="finger{s}" joint="finger{s}" ctrllimited="true" ctrlrange="0 {g.grip_force:.9g}"/>'
        for s in range(2)
    )
    table = '<geom name="table" type="plane" size="0 0 1"/>' if scene.table else ""
    stiff = f'solref="{_numbers(solref)}" solimp="{_numbers(solimp)}"'
    return (
        f'<mujoco model="grasp"><option timestep="{timestep:.9g}" integrator="implicitfast" cone="elliptic" '
        f'impratio="{impratio:.9g}" gravity="0 0 -9.81"/>'
        f'<default><geom condim="3" friction="{mu:.9g} 0.005 0.0001" solref="{_numbers(solref)}" '
        f'solimp="{_numbers(solimp)}"/><joint solreflimit="{_numbers(solref)}" solimplimit="{_numbers(solimp)}"/>'
        "</default>"
        f'<asset>{"".join(assets)}</asset>'
        f'<worldbody>{table}{"".join(bodies)}{hand}</worldbody>'
        f'<contact><exclude body1="finger0" body2="finger1"/></contact>'
        f'<equality><joint name="couple" joint1="finger0" joint2="finger1" {stiff}/>'
        f'<joint name="lock" joint1="finger0" polycoef="0 0 0 0 0" {stiff}/></equality>'
        f"<actuator>{actuators}</actuator></mujoco>"
    )


class PhysicsReferee:
    """Executes grasps on one scene in MuJoCo; builds and settles the model once.

    scene:     the scene; every object must be made of convex pieces.
    gripper:   the gripper (``grasp.gripper.GripperConfig``, default the engine's); its boxes are
               the simulated fingers and palm, its ``grip_force`` what each finger presses with.
    mu:        friction coefficient of every surface (objects, fingers, table).
    timestep:  simulation step (s).
    execution: the motion (:class:`Execution`).
    solref, solimp, impratio: MuJoCo contact softness (time constant, damping ratio), impedance,
               and the friction-to-normal impedance ratio of elliptic cones (see the module doc).
    touch_distance: metres within which a finger counts as touching an object geom.

    Raises InputError for objects without pieces, mu < 0 or a non-positive time step, and
    ImportError naming the ``sim`` extra when MuJoCo is not installed.
    """

    def __init__(
        self,
        scene: Scene,
        gripper: GripperConfig | None = None,
        mu: float = 0.4,
        *,
        timestep: float = 0.002,
        execution: Execution = Execution(),
        solref: tuple[float, float] = (0.004, 1.0),
        solimp: tuple[float, ...] = (0.95, 0.99, 0.001, 0.5, 2.0),
        impratio: float = 10.0,
        touch_distance: float = 5e-4,
    ):
        mujoco = _import_mujoco()
        if not mu >= 0:
            raise InputError(f"friction coefficient mu must be >= 0, got {mu}")
        if not timestep > 0:
            raise InputError(f"timestep must be > 0 seconds, got {timestep}")
        if not scene.objects:
            raise InputError("the scene has no objects to grasp")
        self._mj = mujoco
        self.scene = scene
        self.gripper = gripper or GripperConfig()
        if min(self.gripper.finger_length, self.gripper.finger_width, self.gripper.finger_thickness) <= 0:
            raise InputError("the gripper's fingers need a positive length, width and thickness to be simulated")
        self.mu = float(mu)
        self.execution = execution
        self.timestep = float(timestep)
        self.touch_distance = float(touch_distance)
        xml = _model_xml(mujoco, scene, self.gripper, self.mu, self.timestep, execution.close_speed,
                         tuple(solref), tuple(solimp), float(impratio))
        self.model = m = mujoco.MjModel.from_xml_string(xml)

        def ids(kind, names):
            return np.array([mujoco.mj_name2id(m, kind, n) for n in names], np.int64)

        obj = mujoco.mjtObj
        self._base = int(ids(obj.mjOBJ_BODY, ["base"])[0])
        self._bodies = ids(obj.mjOBJ_BODY, [f"obj{i}" for i in range(len(scene.objects))])
        hand_joints = ids(obj.mjOBJ_JOINT, ["hand_x", "hand_y", "hand_z"])
        finger_joints = ids(obj.mjOBJ_JOINT, ["finger0", "finger1"])
        self._hand_q, self._finger_q = m.jnt_qposadr[hand_joints], m.jnt_qposadr[finger_joints]
        self._hand_v, self._finger_v = m.jnt_dofadr[hand_joints], m.jnt_dofadr[finger_joints]
        self._hand_act = ids(obj.mjOBJ_ACTUATOR, ["hand_x", "hand_y", "hand_z"])
        self._finger_act = ids(obj.mjOBJ_ACTUATOR, ["finger0", "finger1"])
        self._lock = int(ids(obj.mjOBJ_EQUALITY, ["lock"])[0])
        # Per geom: which scene object and part it is (-1 for the table and the gripper), which
        # finger (-1 otherwise), and whether it belongs to the gripper.
        self._geom_object = np.full(m.ngeom, NONE, np.int64)
        self._geom_part = np.full(m.ngeom, NONE, np.int64)
        for i, placed in enumerate(scene.objects):
            for k, piece in enumerate(placed.object.pieces):
                gid = mujoco.mj_name2id(m, obj.mjOBJ_GEOM, f"obj{i}_{k}")
                self._geom_object[gid], self._geom_part[gid] = i, piece.part
        self._finger_geoms = ids(obj.mjOBJ_GEOM, ["finger0", "finger1"])
        self._geom_finger = np.full(m.ngeom, NONE, np.int64)
        self._geom_finger[self._finger_geoms] = (0, 1)
        self._object_geoms = np.flatnonzero(self._geom_object >= 0)
        hand_bodies = ids(obj.mjOBJ_BODY, ["hand", "finger0", "finger1"])
        self._geom_gripper = np.isin(m.geom_bodyid, hand_bodies)

        self.data = mujoco.MjData(m)
        self._settled = mujoco.MjData(m)
        self.settle = self._settle()

    # -- state ------------------------------------------------------------------------------

    def _steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.timestep)))

    def _settle(self) -> SettleReport:
        """Let the objects come to rest with the gripper parked; keep that state for every grasp."""
        mj, m, d = self._mj, self.model, self.data
        m.body_pos[self._base] = _PARKED
        m.body_quat[self._base] = (1.0, 0.0, 0.0, 0.0)
        m.eq_data[self._lock, 0] = 0.0
        mj.mj_resetData(m, d)
        mj.mj_forward(m, d)
        com0, rot0 = d.xipos[self._bodies].copy(), d.xmat[self._bodies].reshape(-1, 3, 3).copy()
        mj.mj_step(m, d, self._steps(self.execution.settle_time))
        mj.mj_forward(m, d)
        com1, rot1 = d.xipos[self._bodies], d.xmat[self._bodies].reshape(-1, 3, 3)
        shift = np.linalg.norm(com1 - com0, axis=1)
        cos = (np.einsum("nij,nij->n", rot0, rot1) - 1.0) / 2.0
        tilt = np.arccos(np.clip(cos, -1.0, 1.0))
        mj.mj_copyData(self._settled, m, d)
        return SettleReport(shift, tilt, (shift > 0.01) | (tilt > np.deg2rad(15.0)))

    def _penetrating(self) -> bool:
        """Whether the gripper penetrates an object or the table (after ``mj_forward``)."""
        n = self.data.ncon
        if n == 0:
            return False
        geoms, dist = np.asarray(self.data.contact.geom[:n]), np.asarray(self.data.contact.dist[:n])
        crossing = self._geom_gripper[geoms[:, 0]] != self._geom_gripper[geoms[:, 1]]
        return bool(np.any(crossing & (dist < 0)))

    def _touched(self) -> tuple[set, set]:
        """Per finger, the (object, part) pairs of the object geoms within ``touch_distance``.

        Distances, not the contact list: a pad pressing at rest can sit a few micrometres off
        the surface in one step and inside it in the next.
        """
        mj, m, d = self._mj, self.model, self.data
        out = (set(), set())
        for f, finger in enumerate(self._finger_geoms):
            for g in self._object_geoms:
                if mj.mj_geomDistance(m, d, int(finger), int(g), self.touch_distance, None) < self.touch_distance:
                    out[f].add((int(self._geom_object[g]), int(self._geom_part[g])))
        return out

    # -- one grasp --------------------------------------------------------------------------

    def _grip_forces(self, target: int) -> tuple[float, float]:
        """Per finger, the summed normal force (N) of its contacts with the target this step."""
        mj, m, d = self._mj, self.model, self.data
        out, wrench = [0.0, 0.0], np.zeros(6)
        for i in range(d.ncon):
            a, b = d.contact.geom[i]
            for f, other in ((self._geom_finger[a], b), (self._geom_finger[b], a)):
                if f >= 0 and self._geom_object[other] == target:
                    mj.mj_contactForce(m, d, i, wrench)
                    out[f] += float(wrench[0])
        return out[0], out[1]

    def _start(self, start: np.ndarray, width: float) -> None:
        """The settled scene with the gripper at the ``start`` pose (world), opening ``width``."""
        mj, m, d = self._mj, self.model, self.data
        m.body_pos[self._base] = start[:3, 3]
        m.body_quat[self._base] = _quat(mj, start[:3, :3])
        mj.mj_copyData(d, m, self._settled)
        travel = 0.5 * (self.gripper.max_opening - width)  # each finger's travel from fully open
        m.eq_data[self._lock, 0] = travel
        d.eq_active[self._lock] = True
        d.qpos[self._hand_q] = 0.0
        d.qpos[self._finger_q] = travel
        d.qvel[self._hand_v] = 0.0
        d.qvel[self._finger_v] = 0.0
        d.ctrl[:] = 0.0
        mj.mj_forward(m, d)

    def _move(self, offsets) -> None:
        """One step per hand target (gripper-frame metres from the start pose)."""
        for offset in offsets:
            self.data.ctrl[self._hand_act] = offset
            self._mj.mj_step(self.model, self.data)

    def _hold(self, offset: np.ndarray, seconds: float) -> None:
        self.data.ctrl[self._hand_act] = offset
        self._mj.mj_step(self.model, self.data, self._steps(seconds))

    def _close(self) -> None:
        """Unlock the opening and press with the grip force until both fingers stall."""
        mj, m, d, ex = self._mj, self.model, self.data, self.execution
        d.eq_active[self._lock] = False
        d.ctrl[self._finger_act] = self.gripper.grip_force
        still, need = 0, self._steps(ex.stall_time)
        for _ in range(self._steps(ex.close_timeout)):
            mj.mj_step(m, d)
            still = still + 1 if np.all(np.abs(d.qvel[self._finger_v]) < ex.stall_speed) else 0
            if still >= need:
                return

    def _run(self, world_pose: np.ndarray, width: float, target: int, part: int) -> tuple:
        """One grasp as the fields of :class:`PhysicsVerdict` (see the module docstring)."""
        d, ex = self.data, self.execution
        start = world_pose.copy()
        start[:3, 3] -= ex.approach_distance * world_pose[:3, 2]
        self._start(start, width)
        com = self._bodies[target]
        z0 = float(d.xipos[com, 2])
        if self._penetrating():
            none = (NONE, NONE)
            return False, False, False, False, True, none, none, (0.0, 0.0), width, 0.0, "start collision"

        grasp = np.array([0.0, 0.0, ex.approach_distance])
        n = self._steps(ex.approach_distance / ex.approach_speed)
        self._move(_min_jerk((k + 1) / n) * grasp for k in range(n))
        self._hold(grasp, ex.pause_time)
        self._close()
        # Everything below reads the state of the last step: its contacts, forces and geoms.
        closed_width = float(self.gripper.max_opening - d.qpos[self._finger_q].sum())
        touched = self._touched()
        forces = self._grip_forces(target)
        finger_objects = tuple(_single({o for o, _ in t}) for t in touched)
        finger_parts = tuple(_single({p for o, p in t if o == target}) for t in touched)
        on_target = [target in {o for o, _ in t} for t in touched]
        on_part = finger_objects == (target, target) and finger_parts == (part, part)

        # Lift along world +z, hold, shake along world x, rest; the servo targets are in the
        # frame of the start pose.
        rot = start[:3, :3]
        up = grasp + rot.T @ np.array([0.0, 0.0, ex.lift_height])
        side = rot.T @ np.array([ex.shake_amplitude, 0.0, 0.0])
        n = self._steps(ex.lift_time)
        self._move(grasp + _min_jerk((k + 1) / n) * (up - grasp) for k in range(n))
        self._hold(up, ex.hold_time)
        lifted_after_hold = d.xipos[com, 2] - z0 >= ex.lifted_height
        if ex.shake_time > 0:
            phase = 2 * np.pi * ex.shake_frequency * self.timestep
            self._move(up + np.sin(phase * (k + 1)) * side for k in range(self._steps(ex.shake_time)))
        self._hold(up, ex.rest_time)
        height = float(d.xipos[com, 2] - z0)
        lifted = height >= ex.lifted_height
        held = all(target in {o for o, _ in t} for t in self._touched())

        checks = (("no contact", any(on_target)), ("one finger", all(on_target)), ("off part", on_part),
                  ("slipped", lifted_after_hold), ("dropped", lifted and held))
        reason = next((name for name, ok in checks if not ok), "")
        return (reason == "", lifted, held, on_part, False, finger_objects, finger_parts, forces, closed_width,
                height, reason)

    # -- public -----------------------------------------------------------------------------

    def _check(self, poses, widths, target_object, target_part):
        return check_grasps(self.scene, poses, widths, self.gripper.max_opening, target_object, target_part,
                            zero_width=True)

    def evaluate(
        self,
        poses: Float[np.ndarray, "G 4 4"],
        widths: Float[np.ndarray, " G"],
        target_object: int,
        target_part: int | str,
    ) -> PhysicsVerdict:
        """Execute G grasps (gripper→camera poses, opening widths in metres) on one target part.

        Raises InputError for non-rigid poses, widths outside [0, max_opening], or a target
        object or part the scene does not have.
        """
        poses, widths, target, part = self._check(poses, widths, target_object, target_part)
        world_from_camera = np.linalg.inv(self.scene.camera_pose)
        rows = [self._run(world_from_camera @ p, float(w), target, part) for p, w in zip(poses, widths)]
        return PhysicsVerdict(*(np.array(column, dtype) for column, dtype in zip(zip(*rows), _DTYPES)))

    def evaluate_one(
        self, pose: Float[np.ndarray, "4 4"], width: float, target_object: int, target_part: int | str
    ) -> PhysicsVerdict:
        """Execute one grasp; the :class:`PhysicsVerdict` fields are scalars / per-finger pairs."""
        pose = np.asarray(pose, np.float64)
        if pose.shape != (4, 4):
            raise InputError(f"grasp pose must be a 4x4 matrix, got shape {pose.shape}")
        if np.ndim(width) != 0:
            raise InputError(f"grasp width must be one number (metres), got shape {np.shape(width)}")
        out = self.evaluate(pose[None], np.asarray([width], np.float64), target_object, target_part)
        return PhysicsVerdict(*(field[0] for field in out))


def _single(values: set) -> int:
    """The one element of a set of ints, NONE when empty, SEVERAL when more."""
    if not values:
        return NONE
    return next(iter(values)) if len(values) == 1 else SEVERAL
