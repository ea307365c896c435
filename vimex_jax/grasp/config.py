"""The grasp settings (paper section 6): one short config, every field a quantity with a meaning.

:class:`GraspConfig` holds what a user of the grasp routines may set: how many particles and
how they are split, the gripper, the pads' friction and the margin kept inside its cone, the
clearances to the scene, the opening's clearance, where the part is read and how deep a
top-down grasp reaches. Metres and radians throughout. It is a frozen, hashable dataclass
registered as a pytree (:func:`vimex_jax.configs.register_config`): the fields declared
``static`` fix array shapes (a change recompiles), every other number is traced (a change
reuses the compilation). Every bad number raises InputError naming its path
(``GraspConfig.cone_margin must be >= 0``); :func:`vimex_jax.configs.replace_path` changes one
by its dotted path (``gripper.grip_force``).

The terms' relative scales and proposal spreads are not settings: they are the module
constants below, fixed once on the benchmark's ``train`` split, and ``docs/presets.md`` gives
each one's measurement.
"""

from __future__ import annotations

import dataclasses

from vimex_jax.configs import check_numbers, register_config, static
from vimex_jax.errors import InputError
from vimex_jax.grasp.gripper import GripperConfig

# The terms' scales (log-weight units) and the proposals' spreads; docs/presets.md, "Fixed
# terms", says why each has its value.
#: Every alignment term's scale: a cosine short of 1 by this costs 1 of log-weight (18° off).
ALIGN_TEMPERATURE = 0.05
#: Visible routine: std of the fingertip-centre proposal around ``x_c - R/2 n_c``, metres.
MID_SIGMA = 0.003
#: Visible routine: std of the closing axis's tilt off the normal (unit-vector units, about 3°).
TILT_SIGMA = 0.05
#: Visible routine: std of the Gaussian penalty on ``‖x_c - R/2 n_c - x_mid‖``, metres.
CENTER_SIGMA = 0.005
#: Visible routine: scale of the concave-contact term (:func:`~vimex_jax.grasp.visible.cavity_width`).
CAVITY_WEIGHT = 3.0
#: Occluded routine: std of the rotation axis ŵ around the surface normal (unit-vector units).
AXIS_SIGMA = 0.3
#: Occluded routine: the least gripper-to-occluded distance is rewarded up to this, metres ...
DISTANCE_CAP = 0.01
#: ... as ``(min(d, cap) - cap) / DISTANCE_TEMPERATURE`` (metres), 0 at best.
DISTANCE_TEMPERATURE = 0.005
#: Both routines: bound of the contrast-normalised part-mass term, ``[-PART_WEIGHT, 0]``.
PART_WEIGHT = 3.0
#: Scan contacts: scale of the friction-cone term (:func:`~vimex_jax.grasp.contacts.scan_contact_term`).
CONE_WEIGHT = 4.0
#: Scan contacts: how far behind a pad's first touch the scan's samples still belong to its
#: contact patch, metres.
CONTACT_DEPTH = 0.0005
#: Scan contacts: metres each pad is widened by on each side when it looks for its contact.
PAD_MARGIN = 0.0015
#: Scan contacts: bound of the term asking both pads to lie on the part
#: (:func:`~vimex_jax.grasp.contacts.scan_part_term`), ``[-SCAN_PART_WEIGHT, 0]``.
SCAN_PART_WEIGHT = 6.0
#: Scan contacts: log-weight charged to a grasp the posed scan passes through.
PIERCE_WEIGHT = 4.0
#: Scan contacts: log-weight per unit of gravity's torque over what the pads resist
#: (:func:`~vimex_jax.grasp.contacts.lever_term`).
LEVER_WEIGHT = 0.1


@register_config
@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Sampling and weighting of the grasps (section 6).

    num_particles:     static: total particles P over both routines (the scan's own candidates
                       take as many rows).
    visible_fraction:  static: share of P drawn by the visible routine, in [0, 1]; the rest are
                       occluded (top-down).
    top_k:             static: how many best particles to index, in [1, num_particles].
    gripper:           the :class:`~vimex_jax.grasp.gripper.GripperConfig`.
    clearance:         the planned opening is the contact width plus this, metres, up to the
                       gripper's ``max_opening``: the visible routine's antipodal distance R,
                       the occluded routine's occupied span on the closing line, the scan's
                       contact span. A grasp keeps at least a quarter of it.
    friction:          the pads' friction coefficient μ: a contact holds when the closing
                       direction is within ``atan(μ)`` of the inward normal.
    cone_margin:       radians kept in hand inside the friction cone: a contact on the scan is
                       weighed as holding within ``atan(μ) - cone_margin``.
    collision_radius:  valid scene points nearer than this to the gripper's solid collide, metres.
    support_clearance: every gripper point stays this far above the scene's support plane, when
                       it has one (:class:`~vimex_jax.grasp.terms.SceneCollision`), metres.
    part_radius:       half edge of the cube the part's share is read in on the field, around
                       the contact (visible) or each finger's predicted contact (occluded), metres.
    insert_depth:      the occluded routine's fingertip centre goes up to this far past the
                       sampled surface point along the approach (uniform from 0), metres.
    """

    num_particles: int = static(1024)
    visible_fraction: float = static(0.75)
    top_k: int = static(16)
    gripper: GripperConfig = GripperConfig()
    clearance: float = 0.02
    friction: float = 0.4
    cone_margin: float = 0.087
    collision_radius: float = 0.005
    support_clearance: float = 0.003
    part_radius: float = 0.01
    insert_depth: float = 0.02

    def __post_init__(self):
        if int(self.num_particles) != self.num_particles or self.num_particles < 1:
            raise InputError(f"GraspConfig.num_particles must be a positive integer, got {self.num_particles}")
        if not 0.0 <= self.visible_fraction <= 1.0:
            raise InputError(f"GraspConfig.visible_fraction must be in [0, 1], got {self.visible_fraction}")
        if not 1 <= self.top_k <= self.num_particles:
            raise InputError(f"GraspConfig.top_k must be in [1, num_particles={self.num_particles}], got {self.top_k}")
        check_numbers(self, "GraspConfig")
        if not isinstance(self.gripper, GripperConfig):
            raise InputError(f"GraspConfig.gripper must be a GripperConfig, got {type(self.gripper).__name__}")

    @property
    def num_visible(self) -> int:
        """Particles drawn by the visible routine (static)."""
        return int(round(self.visible_fraction * self.num_particles))

    @property
    def num_occluded(self) -> int:
        """Particles drawn by the occluded routine (static)."""
        return self.num_particles - self.num_visible
