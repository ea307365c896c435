"""Grasp particles: the types both grasp routines share, mixing, and the best k (paper section 6).

A grasp is a 4×4 pose (gripper → camera, DESIGN.md gripper frame), an opening width, a
log-weight, the routine that proposed it and the part it targets.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from vimex_jax.errors import InputError
from vimex_jax.geometry import se3
from vimex_jax.grasp.affordance import best_indices, normalize_log_weights
from vimex_jax.grasp.gripper import GripperConfig

if TYPE_CHECKING:
    from vimex_jax.grasp.contacts import ContactSurface

VISIBLE = 0
OCCLUDED = 1

_TRACED = (
    "clearance",
    "mid_sigma",
    "tilt_sigma",
    "center_sigma",
    "align_temperature",
    "mass_half_extent",
    "mass_weight",
    "collision_radius",
    "axis_sigma",
    "insert_depth_min",
    "insert_depth_max",
    "occ_distance_cap",
    "occ_temperature",
    "refine_translation_sigma",
    "refine_rotation_sigma",
    "support_clearance",
    "slope_weight",
    "cavity_weight",
    "friction",
    "scan_contact_weight",
    "scan_contact_depth",
    "scan_pad_margin",
    "scan_cone_margin",
    "contact_part_weight",
    "scan_cavity_weight",
    "scan_collision_weight",
    "scan_collision_inset",
    "robust_translation_sigma",
    "robust_rotation_sigma",
)
_STATIC = ("num_particles", "visible_fraction", "top_k", "refine_rounds", "scan_shift", "robust_candidates",
           "robust_moves")


@dataclasses.dataclass(frozen=True)
class GraspConfig:
    """Sampling and weighting of the two grasp particle filters (section 6). Metres, radians.

    Static (fix shapes; a change recompiles):
      num_particles:     total particles P over both routines (default 1024).
      visible_fraction:  share of P drawn by the visible routine, the rest occluded (0.75:
                         fewer than one visible proposal in ten passes its constraints, against
                         most occluded ones; on the grasp benchmark an even split succeeds 1.5
                         and 0.5 points less often on seeds 0 and 1, mean of 4 keys;
                         benchmarks/grasp_sim.md).
      top_k:             how many best particles to index (16).
      refine_rounds:     resample-and-perturb passes after the first draw (0 = plain importance
                         sampling). Each round draws, per routine, as many particles again by
                         weight, moves each by ``refine_translation_sigma`` /
                         ``refine_rotation_sigma`` (about its fingertip centre), re-weighs them
                         and keeps the routine's best half of old ∪ new, so shapes stay fixed.
                         Off by default: on the sim it fills 5-10x more particles with finite
                         weight, but the moves drift occluded grasps off straddling the body
                         (tests/test_grasp.py), which the weights do not forbid, and one round
                         takes the grasp benchmark's seed 0 from 90.6 to 87.0 % (mean of 4 keys;
                         benchmarks/grasp_sim.md).
      scan_shift:        metres each pad is also moved either way across its width (along the
                         gripper's y) when the scan's contacts are judged (``grasp.contacts``),
                         each finger counting its worst angle of the three sweeps; 0 (the
                         default) judges the pads where they are planned and skips the two
                         extra sweeps. A pad pressed into a concave wall touches with a corner
                         whose angle turns by about 2° per millimetre the wall sits off the
                         pad's middle, and a registration is good to a few millimetres. On the
                         grasp benchmark 3 mm lifted key 0 (seed 0 91.7 → 93.8 %, seed 1 93.8
                         → 97.9 %), where it was chosen, but not the other three keys (mean of
                         4 keys 90.6 → 91.7 % and 94.3 → 93.8 %; benchmarks/grasp_sim.md).
      robust_candidates: how many of each routine's heaviest particles the best k are chosen
                         from by their robust weight (0, the default: the best k are the
                         heaviest particles). Each candidate is moved ``robust_moves`` times by
                         ``robust_translation_sigma`` / ``robust_rotation_sigma`` about its
                         fingertip centre and re-weighed; its robust weight is the median of
                         the log-weights of it and its moves (:func:`robust_rank`), the weight
                         it keeps when the object sits a little off where the scene puts it.
                         The log-weights stay the importance weights; only ``best`` changes.
                         Must be at least ``top_k``. On the grasp benchmark 64 moved the
                         mean of 4 keys from 90.6 to 91.1 % (seed 0) and from 94.3 to 90.6 %
                         (seed 1; benchmarks/grasp_sim.md): the misses left are biases of the
                         model, which keep their weight under the moves.
      robust_moves:      moves per candidate (8).
    Traced (a change reuses the compilation):
      gripper:           the :class:`GripperConfig`.
      clearance:         visible: opening = antipodal distance + clearance (2 cm, 1 cm a side:
                         the memory's antipodal distance is blurred by about a centimetre, and
                         a far finger that starts inside the object cannot close on its back;
                         up to ``max_opening``, and a particle keeps at least a quarter of it).
      mid_sigma:         visible: std of the fingertip-centre proposal around
                         ``x_c - R/2 n_c`` (3 mm).
      tilt_sigma:        visible: std of the closing-axis perturbation away from the normal
                         (0.05, in units of the unit normal, i.e. about 3°).
      center_sigma:      visible weight: Gaussian penalty std on
                         ``‖x_c - R/2 n_c - x_mid‖`` (5 mm).
      align_temperature: visible weight: ``(|ŵ·n_c| - 1) / align_temperature`` (0.05).
      mass_half_extent:  half edge of the cube V of the part-mass term (1 cm).
      mass_weight:       scale of the part term, which is contrast-normalised and bounded to
                         [-mass_weight, 0] (:func:`~vimex_jax.grasp.visible.part_term`), so the
                         same weight picks the part on the sim's compressed classical field
                         (0.38 against 0.33) and stays below the collision terms on a crisp one
                         (3).
      collision_radius:  scene points nearer than this to the gripper solid collide (5 mm).
      axis_sigma:        occluded: std of the rotation axis ŵ around the surface normal (0.3).
      insert_depth_min/max: occluded: how far past the sampled surface point the fingertip
                         centre goes along the approach, uniform (0 to 2 cm).
      occ_distance_cap:  occluded weight: the min gripper-to-occluded distance is rewarded up to
                         this distance (1 cm; a cap near half the opening rewards grippers that
                         keep away from the body altogether instead of straddling it) ...
      occ_temperature:   ... as ``(min(d, cap) - cap) / occ_temperature`` (5 mm), so the term is
                         0 at best, like every other term.
      refine_translation_sigma: std of a refinement step's fingertip-centre move (2 mm).
      refine_rotation_sigma:    std of a refinement step's rotation angle, radians (0.1).
      robust_translation_sigma: std of a robust move's fingertip-centre shift (2 mm, a
                         registration's error).
      robust_rotation_sigma:    std of a robust move's rotation angle, radians (0.05, 3°).
      support_clearance: every gripper point must stay this far above the support plane of
                         the scene, when it has one (:class:`SceneCollision`; 3 mm).
      slope_weight:      visible weight: scale of the far-contact term ``(cos φ - 1) /
                         align_temperature``, with ``tan φ = |∇R|`` the slope of the antipodal
                         distance along the surface (:func:`~vimex_jax.grasp.visible.far_tilt`).
                         0, off: where the memory's records disagree, the slope of the
                         expected distance is noise, and on the sim benchmark the term cost
                         3-4 points of success; 1 weighs it like the alignment.
      cavity_weight:     visible weight: scale of the concave-contact term ``(cos θ - 1) /
                         align_temperature`` with ``sin θ = finger_width / L``, ``L`` the
                         empty width in front of the contact
                         (:func:`~vimex_jax.grasp.visible.cavity_width`; 3; 0 turns it off).
      friction:          the pads' friction coefficient μ: a contact holds when the closing
                         direction is within atan(μ) of the inward normal (0.4).
      scan_contact_weight: both routines, when the scene gives a registered scan
                         (``SceneCollision.surface``): scale of the friction-cone term of both
                         fingers' contacts on it, ``-Σ max(0, cos atan(μ) - cos θ) /
                         align_temperature`` (:func:`~vimex_jax.grasp.contacts.scan_contact_term`;
                         4; 0 turns it off). The term is linear in the cosine, which is flat
                         near the cone's edge: at weight 1 a pad 5° past the kept cone cost 0.7
                         of log-weight, less than the spread between the best particles.
      scan_contact_depth: how far behind a pad's first touch the scan's samples still belong to
                         its contact patch (0.5 mm). A flat pad inside a concave wall touches
                         with its corners first, where the wall turns away from the closing
                         direction; a deeper patch reaches the pad's middle and calls a mug's
                         wall pinch square (2 mm did, and the grasp benchmark's best grasps
                         were such pinches, outside the referee's cone).
      scan_pad_margin:   metres the pad is widened by when it looks for its contact on the
                         scan (1.5 mm). The scan is a set of samples a few millimetres apart: the
                         corner a flat pad presses into a concave wall with usually falls
                         between them, and the sample met instead lies nearer the pad's middle,
                         where the wall is nearer square. A margin of about half the spacing
                         finds a sample at the corner's angle or past it.
      scan_cone_margin:  radians kept in hand on the friction cone of the scan's contacts
                         (0.087, 5°): a contact counts as holding within ``atan(μ) -
                         scan_cone_margin`` of the inward normal. A registration is good to a
                         few degrees, and a grasp planned at the cone's edge slips when the fit
                         is off by one; a stretched scan reads a pad's corner in a concave wall
                         squarer than the wall it stands for (the blue mug's inner wall, by up
                         to 5° at the benchmark's rim pinches).
      contact_part_weight: both routines, when the registered scan carries part probabilities
                         (``ContactSurface.part_prob``): scale of the term that asks both
                         fingers' contacts on the scan to lie on the target part
                         (:func:`~vimex_jax.grasp.contacts.scan_part_term`; 0 turns it
                         off). 6, twice ``mass_weight``: with the annotated instance's scan
                         labelled from the scribbles (``DemoConfig.scan_labels``) the pads'
                         parts are sharper than the field's, and on the grasp benchmark 6
                         against 3 takes seed 0 from 94.3 % to 95.3 % (the red drill's handle
                         and top at every key) and leaves seed 1 at 94.8 %.
      scan_cavity_weight: both routines, when the registered scan carries its cavity widths
                         (``ContactSurface.cavity``): scale of the term that charges each pad
                         pressed into a hollow of the scan as ``cavity_weight`` charges the
                         near contact on the field, the far pad included
                         (:func:`~vimex_jax.grasp.contacts.scan_cavity_term`; 0, the default,
                         turns it off). On the grasp benchmark 3 alone costs a point (seed 0
                         90.6 → 89.6 %, seed 1 94.3 → 93.8 %, mean of 4 keys): the blue mug's
                         rim pinches give way to grasps on its handle, whose parts the scan's
                         descriptors read as body (measured with 2° kept on the cones, weight
                         1). With the scan's parts labelled from the
                         scribbles and read on every fit, stretched ones too, seed 0 reaches
                         93.2 % and seed 1 falls to 90.6 % (benchmarks/grasp_sim.md).
      scan_collision_weight: both routines, when the scene gives a registered scan: log-weight
                         charged to a grasp the scan passes through, a valid sample inside a
                         finger or the palm (``ScanContacts.pierced``; 4; 0 turns it off). The
                         field's voxels (4 mm on the benchmark) let the palm settle a millimetre
                         or two into a mug's rim or a pan's wall; the scan's samples are tested
                         against the gripper's boxes themselves. Soft, not a constraint: a
                         stretched fit can put a sample a few millimetres off the instance. On
                         the grasp benchmark it takes seed 1 from 94.8 % to 95.8 % (the first
                         mug's and the first pan's bodies at every key) and leaves seed 0 at
                         95.3 %.
      scan_collision_inset: metres a sample must lie inside a box, from its faces, to count
                         (0: any sample inside). The referee counts a gripper point a
                         millimetre inside the mesh; with 1.5 mm forgiven, the palm faces
                         resting 1–2 mm into the rims of the benchmark's misses went uncharged
                         and nothing changed.
    """

    num_particles: int = 1024
    visible_fraction: float = 0.75
    top_k: int = 16
    gripper: GripperConfig = GripperConfig()
    clearance: float = 0.02
    mid_sigma: float = 0.003
    tilt_sigma: float = 0.05
    center_sigma: float = 0.005
    align_temperature: float = 0.05
    mass_half_extent: float = 0.01
    mass_weight: float = 3.0
    collision_radius: float = 0.005
    axis_sigma: float = 0.3
    insert_depth_min: float = 0.0
    insert_depth_max: float = 0.02
    occ_distance_cap: float = 0.01
    occ_temperature: float = 0.005
    refine_rounds: int = 0
    refine_translation_sigma: float = 0.002
    refine_rotation_sigma: float = 0.1
    support_clearance: float = 0.003
    slope_weight: float = 0.0
    cavity_weight: float = 3.0
    friction: float = 0.4
    scan_contact_weight: float = 4.0
    scan_contact_depth: float = 0.0005
    scan_pad_margin: float = 0.0015
    scan_cone_margin: float = 0.087
    scan_shift: float = 0.0
    contact_part_weight: float = 6.0
    scan_cavity_weight: float = 0.0
    scan_collision_weight: float = 4.0
    scan_collision_inset: float = 0.0
    robust_candidates: int = 0
    robust_moves: int = 8
    robust_translation_sigma: float = 0.002
    robust_rotation_sigma: float = 0.05

    def __post_init__(self):
        if int(self.num_particles) != self.num_particles or self.num_particles < 1:
            raise InputError(f"GraspConfig.num_particles must be a positive integer, got {self.num_particles}")
        if not 0.0 <= self.visible_fraction <= 1.0:
            raise InputError(f"GraspConfig.visible_fraction must be in [0, 1], got {self.visible_fraction}")
        if not 1 <= self.top_k <= self.num_particles:
            raise InputError(f"GraspConfig.top_k must be in [1, num_particles={self.num_particles}], got {self.top_k}")
        if int(self.refine_rounds) != self.refine_rounds or self.refine_rounds < 0:
            raise InputError(f"GraspConfig.refine_rounds must be an integer >= 0, got {self.refine_rounds}")
        for name in ("robust_candidates", "robust_moves"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise InputError(f"GraspConfig.{name} must be an integer >= 0, got {value}")
        if self.robust_candidates and self.robust_candidates < self.top_k:
            raise InputError(f"GraspConfig.robust_candidates must be 0 or at least top_k={self.top_k}, "
                             f"got {self.robust_candidates}")
        if self.robust_candidates and self.robust_moves < 1:
            raise InputError("GraspConfig.robust_moves must be at least 1 when robust_candidates is set, got 0")
        for name in (*_TRACED, "scan_shift"):
            value = getattr(self, name)
            # Traced or placeholder leaves appear when JAX rebuilds the config; only check numbers.
            if isinstance(value, (int, float)) and not value >= 0:
                raise InputError(f"GraspConfig.{name} must be >= 0, got {value}")
        for name in ("center_sigma", "align_temperature", "occ_temperature", "mid_sigma"):
            value = getattr(self, name)
            if isinstance(value, (int, float)) and not value > 0:
                raise InputError(f"GraspConfig.{name} must be > 0, got {value}")

    @property
    def num_visible(self) -> int:
        """Particles drawn by the visible routine (static)."""
        return int(round(self.visible_fraction * self.num_particles))

    @property
    def num_occluded(self) -> int:
        """Particles drawn by the occluded routine (static)."""
        return self.num_particles - self.num_visible


jax.tree_util.register_dataclass(GraspConfig, data_fields=["gripper", *_TRACED], meta_fields=list(_STATIC))


class SceneCollision(NamedTuple):
    """What of the scene outside the object the gripper must not touch.

    points:  (S, 3) observed points (e.g. the table around the object), metres, camera frame,
             padded; valid: (S,) which rows are real points.
    support: optional (4,) plane ``(n, offset)`` the object stands on, ``n · x + offset`` the
             height above it with the camera on the positive side (``proposals.Plane``). Every
             gripper point must stay ``GraspConfig.support_clearance`` above it, including under
             the object, where the camera sees no table points. None: no plane test; a zero
             normal with a positive offset is a plane nothing is below.
    surface: optional :class:`~vimex_jax.grasp.contacts.ContactSurface`, the object's registered
             scan; both fingers' contacts on it are weighed (``GraspConfig.scan_contact_weight``).
             None: no scan term.
    """

    points: Float[Array, "S 3"]
    valid: Bool[Array, "S"]
    support: Float[Array, "4"] | None = None
    surface: "ContactSurface | None" = None


def below_support(scene: SceneCollision, points: Float[Array, "3 P"], clearance) -> Bool[Array, ""]:
    """Whether any of the axis-major camera-frame ``points`` lies less than ``clearance`` above
    ``scene.support`` (False without a plane)."""
    if scene.support is None:
        return jnp.bool_(False)
    n, offset = scene.support[:3], scene.support[3]
    height = n[0] * points[0] + n[1] * points[1] + n[2] * points[2] + offset
    return jnp.any(height < clearance)


class GraspContext(NamedTuple):
    """What a grasp log-density reads besides the field: the scene, the targeted part index and
    the config (a pytree, so its traced numbers do not recompile)."""

    scene: SceneCollision
    part: Int[Array, ""]
    config: GraspConfig


class GraspSample(NamedTuple):
    """One grasp particle's decision variables.

    pose:    (4, 4) gripper → camera.
    width:   () opening, metres.
    contact: (3,) the sampled surface point (visible: the contact x_c; occluded: the surface
             point the approach passes through).
    """

    pose: Float[Array, "4 4"]
    width: Float[Array, ""]
    contact: Float[Array, "3"]


class GraspParticles(NamedTuple):
    """Every grasp particle of both routines, mixed and normalised (section 6).

    pose:       (P, 4, 4) gripper → camera.
    width:      (P,) opening, metres.
    contact:    (P, 3) sampled surface point, metres.
    log_weight: (P,) normalised log-weights; ``-inf`` marks violated constraints; all ``-inf``
                when no grasp is admissible (never NaN).
    routine:    (P,) int32, ``VISIBLE`` (0) or ``OCCLUDED`` (1).
    part:       (P,) int32, the targeted part.
    best:       (K,) indices into P sorted by weight, heaviest first.
    """

    pose: Float[Array, "P 4 4"]
    width: Float[Array, "P"]
    contact: Float[Array, "P 3"]
    log_weight: Float[Array, "P"]
    routine: Int[Array, "P"]
    part: Int[Array, "P"]
    best: Int[Array, "K"]

    @property
    def any_feasible(self) -> Bool[Array, ""]:
        """Whether at least one particle has non-zero weight."""
        return jnp.any(jnp.isfinite(self.log_weight))


def perturb(key: PRNGKeyArray, sample: GraspSample, translation_sigma, rotation_sigma) -> GraspSample:
    """One random move of a grasp: rotate about a random axis through the fingertip centre by
    ``N(0, rotation_sigma²)`` and shift that centre by ``N(0, translation_sigma²)`` per axis;
    width and contact stay (the weights judge the moved pose against them)."""
    k_axis, k_angle, k_shift = jax.random.split(key, 3)
    axis = jax.random.normal(k_axis, (3,))
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-12)
    angle = rotation_sigma * jax.random.normal(k_angle, ())
    rot = se3.rotation_about_axis(axis, angle) @ sample.pose[:3, :3]
    origin = sample.pose[:3, 3] + translation_sigma * jax.random.normal(k_shift, (3,))
    return GraspSample(se3.pose(rot, origin), sample.width, sample.contact)


def refine(
    key: PRNGKeyArray,
    samples: GraspSample,
    log_weight: Float[Array, "Pr"],
    reweigh: Callable[[GraspSample], Float[Array, "Pr"]],
    config: GraspConfig,
) -> tuple[GraspSample, Float[Array, "Pr"]]:
    """``config.refine_rounds`` resample–perturb–re-weigh passes over one routine's Pr particles
    (see :class:`GraspConfig`); returns Pr particles, the best of every round's old ∪ new.

    With no finite weight the resampling is uniform and the set stays all ``-inf``."""
    n = log_weight.shape[0]
    for k in jax.random.split(key, config.refine_rounds):
        k_pick, k_move = jax.random.split(k)
        logits = jnp.where(jnp.any(jnp.isfinite(log_weight)), log_weight, 0.0)
        # Systematic resampling: one uniform draw and a binary search per particle (a
        # categorical draw would cost n Gumbel numbers per particle), lower variance too.
        cdf = jnp.cumsum(jax.nn.softmax(logits))
        u = (jnp.arange(n) + jax.random.uniform(k_pick, ())) / n * cdf[-1]
        pick = jnp.minimum(jnp.searchsorted(cdf, u, side="right"), n - 1)
        moved = jax.vmap(perturb, in_axes=(0, 0, None, None))(
            jax.random.split(k_move, n), jax.tree.map(lambda a: a[pick], samples),
            config.refine_translation_sigma, config.refine_rotation_sigma,
        )
        pooled = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), samples, moved)
        pooled_w = jnp.concatenate([log_weight, reweigh(moved)])
        keep = jnp.argsort(-jnp.where(jnp.isfinite(pooled_w), pooled_w, -jnp.inf), stable=True)[:n]
        samples, log_weight = jax.tree.map(lambda a: a[keep], pooled), pooled_w[keep]
    return samples, log_weight


def robust_rank(
    key: PRNGKeyArray,
    samples: GraspSample,
    log_weight: Float[Array, "Pr"],
    reweigh: Callable[[GraspSample], Float[Array, "M"]],
    config: GraspConfig,
) -> Float[Array, "Pr"]:
    """The robust log-weight of one routine's ``config.robust_candidates`` heaviest particles,
    ``-inf`` for the others (the ranking :func:`mix` picks the best k by).

    Each candidate g is moved J = ``config.robust_moves`` times (:func:`perturb` with the
    robust sigmas) and scored by the median of the J + 1 log-weights of it and its moves (the
    lower median when J + 1 is even): the weight it keeps in at least half of them. A grasp at
    the edge of a constraint (a pad corner at the friction cone's rim, a finger a millimetre off
    a surface) loses it in most moves, and scores -inf when more than half are refused; one
    inside its constraints keeps most of it. (The mean of the weights, ``log Σ exp / (J+1)``,
    would follow the heaviest move instead: the weights span orders of magnitude.)
    """
    n = log_weight.shape[0]
    m, moves = min(config.robust_candidates, n), config.robust_moves
    top_w, top = jax.lax.top_k(log_weight, m)
    candidates = jax.tree.map(lambda a: jnp.repeat(a[top], moves, axis=0), samples)
    moved = jax.vmap(perturb, in_axes=(0, 0, None, None))(
        jax.random.split(key, m * moves), candidates, config.robust_translation_sigma, config.robust_rotation_sigma
    )
    pooled = jnp.concatenate([top_w[:, None], reweigh(moved).reshape(m, moves)], axis=1)
    pooled = jnp.where(jnp.isnan(pooled), -jnp.inf, pooled)
    score = jnp.where(jnp.isfinite(top_w), jnp.sort(pooled, axis=1)[:, moves // 2], -jnp.inf)
    return jnp.full(n, -jnp.inf, log_weight.dtype).at[top].set(score)


def mix(
    sets: dict[int, tuple[GraspSample, Float[Array, "Pr"]]],
    part: Int[Array, ""],
    top_k: int,
    rank: dict[int, Float[Array, "Pr"]] | None = None,
) -> GraspParticles:
    """Concatenate per-routine particles ``{routine: (samples, unnormalised log-weights)}`` and
    normalise them jointly (section 6: "the two particle filters ... are then mixed").

    The routines' shares of the particles are fixed by the config; weights are normalised over
    the union, so a routine whose particles satisfy the loss better carries more of the mass.
    A routine with no admissible particle contributes only ``-inf``; all ``-inf`` stays ``-inf``.
    ``rank`` ({routine: (Pr,) scores}, e.g. :func:`robust_rank`) orders ``best`` instead of the
    log-weights.
    """
    pieces = [(routine, s, w) for routine, (s, w) in sorted(sets.items()) if w.shape[0] > 0]
    pose = jnp.concatenate([s.pose for _, s, _ in pieces])
    width = jnp.concatenate([s.width for _, s, _ in pieces])
    contact = jnp.concatenate([s.contact for _, s, _ in pieces])
    logw = normalize_log_weights(jnp.concatenate([w for _, _, w in pieces]))
    routine = jnp.concatenate([jnp.full(w.shape, r, jnp.int32) for r, _, w in pieces])
    part_ids = jnp.full(logw.shape, part, jnp.int32)
    order = logw if rank is None else jnp.concatenate([rank[r] for r, _, _ in pieces])
    return GraspParticles(pose, width, contact, logw, routine, part_ids, best_indices(order, top_k))
