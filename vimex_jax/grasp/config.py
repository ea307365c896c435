"""Configs of the two grasp particle filters (paper section 6), one per group of terms.

:class:`GraspConfig` holds the particle counts and the shared alignment temperature, and one
nested config per group of terms, named by what reads it: :class:`VisibleGraspConfig`
(``grasp.visible``), :class:`OccludedGraspConfig` (``grasp.occluded``), :class:`PartMassConfig`
and :class:`CollisionConfig` (both routines), :class:`ScanContactConfig` (``grasp.contacts``,
when the scene carries a registered scan). Metres and radians throughout. Every config is a
frozen, hashable dataclass registered as a pytree (:func:`vimex_jax.configs.register_config`):
the fields declared ``static`` fix array shapes (a change recompiles), every other number is
traced (a change reuses the compilation). Why each default has its value is in
``docs/presets.md`` ("Grasp terms").

Every bad number raises InputError naming its path (``GraspConfig.scan.cone_margin must be >=
0``); :func:`vimex_jax.configs.replace_path` changes one by its dotted path.
"""

from __future__ import annotations

import dataclasses

from vimex_jax.configs import check_numbers, register_config, static
from vimex_jax.errors import InputError
from vimex_jax.grasp.gripper import GripperConfig


@register_config
@dataclasses.dataclass(frozen=True)
class VisibleGraspConfig:
    """The visible routine's proposal and weight (:mod:`vimex_jax.grasp.visible`).

    mid_sigma:     std of the fingertip-centre proposal around ``x_c - R/2 n_c``, metres (> 0).
    tilt_sigma:    std of the closing-axis perturbation away from the normal, in units of the
                   unit normal (0.05 is about 3°).
    center_sigma:  std of the Gaussian penalty on ``‖x_c - R/2 n_c - x_mid‖``, metres (> 0).
    cavity_weight: scale of the concave-contact term ``(cos θ - 1) / align_temperature`` with
                   ``sin θ = finger_width / L``, ``L`` the empty width in front of the contact
                   (:func:`~vimex_jax.grasp.visible.cavity_width`); 0 turns it off.
    """

    mid_sigma: float = 0.003
    tilt_sigma: float = 0.05
    center_sigma: float = 0.005
    cavity_weight: float = 3.0

    def __post_init__(self):
        check_numbers(self, "GraspConfig.visible", positive=("mid_sigma", "center_sigma"))


@register_config
@dataclasses.dataclass(frozen=True)
class OccludedGraspConfig:
    """The occluded (top-down) routine's proposal and weight (:mod:`vimex_jax.grasp.occluded`).

    axis_sigma:       std of the rotation axis ŵ around the surface normal (unit-vector units).
    insert_depth_min: least distance past the sampled surface point the fingertip centre goes
                      along the approach, metres ...
    insert_depth_max: ... and the most (uniform between the two).
    distance_cap:     the least gripper-to-occluded distance d is rewarded up to this, metres ...
    temperature:      ... as ``(min(d, cap) - cap) / temperature`` (metres, > 0), 0 at best.
    """

    axis_sigma: float = 0.3
    insert_depth_min: float = 0.0
    insert_depth_max: float = 0.02
    distance_cap: float = 0.01
    temperature: float = 0.005

    def __post_init__(self):
        check_numbers(self, "GraspConfig.occluded", positive=("temperature",))


@register_config
@dataclasses.dataclass(frozen=True)
class PartMassConfig:
    """The part-mass term of both routines (:func:`~vimex_jax.grasp.visible.part_term`).

    half_extent: half edge of the cube around the contact (visible) or the fingertip centre
                 (occluded) the part's share is read in, metres.
    weight:      scale of the term, which is contrast-normalised and bounded to ``[-weight, 0]``.
    """

    half_extent: float = 0.01
    weight: float = 3.0

    def __post_init__(self):
        check_numbers(self, "GraspConfig.part_mass")


@register_config
@dataclasses.dataclass(frozen=True)
class CollisionConfig:
    """The collision constraints of both routines against the scene outside the object.

    radius:            valid scene points nearer than this to the gripper's solid collide, metres.
    support_clearance: every gripper point must stay this far above the scene's support plane,
                       when it has one (:class:`~vimex_jax.grasp.terms.SceneCollision`), metres.
    """

    radius: float = 0.005
    support_clearance: float = 0.003

    def __post_init__(self):
        check_numbers(self, "GraspConfig.collision")


@register_config
@dataclasses.dataclass(frozen=True)
class ScanContactConfig:
    """Both fingers' contacts on a registered scan (:mod:`vimex_jax.grasp.contacts`), weighed
    when the scene carries one (``SceneCollision.surface``); without a scan none is read.

    friction:        the pads' friction coefficient μ: a contact holds when the closing
                     direction is within ``atan(μ)`` of the inward normal.
    contact_weight:  scale of the friction-cone term ``-Σ_fingers max(0, cos(atan(μ) - m) -
                     cos θ) / align_temperature``
                     (:func:`~vimex_jax.grasp.contacts.scan_contact_term`); 0 turns it off.
    contact_depth:   how far behind a pad's first touch the scan's samples still belong to its
                     contact patch, metres.
    pad_margin:      metres the pad is widened by on each side when it looks for its contact.
    cone_margin:     m, radians kept in hand on the friction cone: a contact holds within
                     ``atan(μ) - m`` of the inward normal.
    part_weight:     scale of the term asking both contacts to lie on the target part, when the
                     scan carries part probabilities
                     (:func:`~vimex_jax.grasp.contacts.scan_part_term`); 0 turns it off.
    collision_weight: log-weight charged to a grasp the scan passes through (a valid sample
                     inside a finger or the palm, ``ScanContacts.pierced``); 0 turns it off.
    lever_weight:    log-weight per unit of gravity's torque over what the two pads resist, at
                     a grip force equal to the weight (:func:`~vimex_jax.grasp.contacts.
                     lever_term`); 0 turns it off.
    """

    friction: float = 0.4
    contact_weight: float = 4.0
    contact_depth: float = 0.0005
    pad_margin: float = 0.0015
    cone_margin: float = 0.087
    part_weight: float = 6.0
    collision_weight: float = 4.0
    lever_weight: float = 0.1

    def __post_init__(self):
        check_numbers(self, "GraspConfig.scan")


_NESTED = {
    "gripper": GripperConfig,
    "visible": VisibleGraspConfig,
    "occluded": OccludedGraspConfig,
    "part_mass": PartMassConfig,
    "collision": CollisionConfig,
    "scan": ScanContactConfig,
}


@register_config
@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Sampling and weighting of the two grasp particle filters (section 6).

    num_particles:     static: total particles P over both routines.
    visible_fraction:  static: share of P drawn by the visible routine, in [0, 1]; the rest are
                       occluded.
    top_k:             static: how many best particles to index, in [1, num_particles].
    gripper:           the :class:`~vimex_jax.grasp.gripper.GripperConfig`.
    clearance:         the planned opening is the contact width plus this, metres, up to the
                       gripper's ``max_opening``: the visible routine's antipodal distance R,
                       the occluded routine's occupied span on the closing line. A visible
                       particle keeps at least a quarter of it.
    align_temperature: the scale of every alignment term, > 0: the visible routine's
                       ``(|ŵ·n_c| - 1) / align_temperature``, its concave-contact term, the
                       occluded contact cosines and the scan's friction cones.
    visible, occluded, part_mass, collision, scan: the terms' configs (module docstring).
    """

    num_particles: int = static(1024)
    visible_fraction: float = static(0.75)
    top_k: int = static(16)
    gripper: GripperConfig = GripperConfig()
    clearance: float = 0.02
    align_temperature: float = 0.05
    visible: VisibleGraspConfig = VisibleGraspConfig()
    occluded: OccludedGraspConfig = OccludedGraspConfig()
    part_mass: PartMassConfig = PartMassConfig()
    collision: CollisionConfig = CollisionConfig()
    scan: ScanContactConfig = ScanContactConfig()

    def __post_init__(self):
        if int(self.num_particles) != self.num_particles or self.num_particles < 1:
            raise InputError(f"GraspConfig.num_particles must be a positive integer, got {self.num_particles}")
        if not 0.0 <= self.visible_fraction <= 1.0:
            raise InputError(f"GraspConfig.visible_fraction must be in [0, 1], got {self.visible_fraction}")
        if not 1 <= self.top_k <= self.num_particles:
            raise InputError(f"GraspConfig.top_k must be in [1, num_particles={self.num_particles}], got {self.top_k}")
        check_numbers(self, "GraspConfig", positive=("align_temperature",))
        for name, kind in _NESTED.items():
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise InputError(f"GraspConfig.{name} must be a {kind.__name__}, got {type(value).__name__}")

    @property
    def num_visible(self) -> int:
        """Particles drawn by the visible routine (static)."""
        return int(round(self.visible_fraction * self.num_particles))

    @property
    def num_occluded(self) -> int:
        """Particles drawn by the occluded routine (static)."""
        return self.num_particles - self.num_visible
