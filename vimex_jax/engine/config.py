"""The engine's configuration: frozen, hashable, nested by stage; every field is static.

``EngineConfig()`` is :meth:`EngineConfig.paper`, the paper's one-view behaviour.
:meth:`EngineConfig.sim_benchmark` is what the demo and the grasp benchmark run (shape
completion on, the depth proposer set for the simulator's table tops); ``docs/presets.md`` says
why each of its values was chosen. A config holds numbers and nested configs only; the
featurizer is passed beside it (:func:`~vimex_jax.engine.stages.infer_arrays`,
:class:`~vimex_jax.engine.Engine`), and :meth:`EngineConfig.for_featurizer` copies its crop and
patch grid in.
"""

from __future__ import annotations

import dataclasses

from vimex_jax.errors import InputError
from vimex_jax.fields import FieldConfig
from vimex_jax.geometry.register import RegisterConfig
from vimex_jax.grasp import GraspConfig
from vimex_jax.proposals import DepthProposerConfig
from vimex_jax.recognition.device import SearchBudget
from vimex_jax.task import TaskCapacity

#: The padded task sizes of a default engine.
DEFAULT_CAPACITY = TaskCapacity(objects=4, positives=16, negatives=8, excluded=64, parts=4, memory=4096,
                                metadata_dim=1, shape=8192, grasps=2048)


@dataclasses.dataclass(frozen=True)
class ShapeCompletion:
    """How a detection's scanned shape (``TaskDescription.set_shape``) completes its field.

    register:      how the scan is fitted to the detection (:mod:`vimex_jax.geometry.register`);
                   a fit that fails its thresholds (another instance, a bad mask) leaves the
                   one-view field.
    part_weight:   how far a fitted scan's own part readings count (``fields.scan_parts``):
                   each voxel's part probabilities are multiplied by the posed scan's near it,
                   raised to this power; 0 leaves the parts to the view alone.
    part_radius:   metres; the reach of a voxel's reading on the posed scan (a cube).
    label_stretch: the most a fit may stretch the scan along any axis (``|scale − 1|``) for the
                   scan's part labels (``set_shape_parts``) to be read on it; a fit stretched
                   further is of another instance, whose part borders the labels miss, and reads
                   the samples' descriptors instead. A rigid fit always reads them.
    scan_grasps:   a fitted detection is grasped with its scan's own antipodal candidates
                   (``TaskDescription.set_shape``; :mod:`vimex_jax.grasp.carried`), posed by the
                   fit; the particle filter runs where no fit passes or none of them is
                   admissible. False: the particle filter everywhere, its weights reading the
                   posed scan's contacts.
    tie_margin:    a proposal whose second-nearest accepting object's best positive lies within
                   this of the nearest one's has both objects' scans fitted, and the better fit
                   takes it (a fit that passes beats one that fails; of two that pass the lower
                   ``(1 − inliers) + violation_weight · violation`` wins). 0: the nearest
                   positive always wins (unless its fit is refused: ``refits``).
    refits:        a detection whose fit is refused tries the scans of up to this many more of
                   the objects that accept its proposal, nearest positive first; the first whose
                   fit passes takes the detection (a scan of another object rarely explains the
                   view). 0: the detection keeps its object with the one-view field.
    """

    register: RegisterConfig = RegisterConfig()
    part_weight: float = 1.0
    part_radius: float = 0.005
    label_stretch: float = 0.05
    scan_grasps: bool = True
    tie_margin: float = 0.05
    refits: int = 3

    def __post_init__(self):
        for name, ok in (("part_weight", self.part_weight >= 0), ("part_radius", self.part_radius > 0),
                         ("label_stretch", self.label_stretch >= 0), ("tie_margin", self.tie_margin >= 0)):
            if not ok:
                raise InputError(f"ShapeCompletion.{name} must be {'> 0' if name == 'part_radius' else '>= 0'}, "
                                 f"got {getattr(self, name)}")
        if isinstance(self.refits, bool) or int(self.refits) != self.refits or self.refits < 0:
            raise InputError(f"ShapeCompletion.refits must be an integer >= 0, got {self.refits}")
        object.__setattr__(self, "refits", int(self.refits))  # 3.0 from a command line


@dataclasses.dataclass(frozen=True)
class Obstacles:
    """The scene points a grasp must not collide with (outside the object's mask).

    points: how many, the nearest to the object's box; stride: pixel stride of the point image
    they are drawn from; reach: metres around the box beyond which points are ignored.
    """

    points: int = 256
    stride: int = 4
    reach: float = 0.12

    def __post_init__(self):
        for name in ("points", "stride"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InputError(f"Obstacles.{name} must be a positive integer, got {value!r}")
        if not self.reach >= 0:
            raise InputError(f"Obstacles.reach must be >= 0 metres, got {self.reach}")


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """Every size and setting of the compiled scene → grasps path (a change recompiles).

    image_size:     (H, W) of the scenes, pixels.
    crop_size:      the featurizer's square crop, pixels (its patch grid is ``fields``').
    max_proposals:  Q, mask-proposal slots per scene.
    max_detections: slots that get fields and grasps (detections are packed first); ``None``
                    means every proposal slot.
    capacity:       the padded task sizes (:class:`~vimex_jax.task.TaskCapacity`, every size set).
    recognition:    the on-device any-top-K search's budget and solver
                    (:class:`~vimex_jax.recognition.device.SearchBudget`).
    fields:         the object grid and the part / metadata fields (:class:`~vimex_jax.fields.
                    FieldConfig`; its ``metadata_scale`` is β of the metadata softmax).
    shape:          shape completion (:class:`ShapeCompletion`), or ``None`` for the paper's
                    one-view fields; an object without a scan keeps its one-view field anyway.
    grasp:          the grasp particles and their weight (:class:`~vimex_jax.grasp.GraspConfig`).
    obstacles:      the scene points the gripper avoids (:class:`Obstacles`).
    proposer:       the built-in depth proposer (its ``max_proposals`` follows ``max_proposals``).
    """

    image_size: tuple[int, int] = (480, 640)
    crop_size: int = 224
    max_proposals: int = 8
    max_detections: int | None = None
    capacity: TaskCapacity = DEFAULT_CAPACITY
    recognition: SearchBudget = SearchBudget()
    fields: FieldConfig = FieldConfig(metadata_scale=100.0)
    shape: ShapeCompletion | None = None
    grasp: GraspConfig = GraspConfig()
    obstacles: Obstacles = Obstacles()
    proposer: DepthProposerConfig = DepthProposerConfig()

    def __post_init__(self):
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise InputError(f"EngineConfig.image_size must be (H, W) positive, got {self.image_size}")
        object.__setattr__(self, "image_size", tuple(int(n) for n in self.image_size))
        for name in ("crop_size", "max_proposals"):
            value = getattr(self, name)
            if int(value) != value or value < 1:
                raise InputError(f"EngineConfig.{name} must be a positive integer, got {value!r}")
        for f in dataclasses.fields(TaskCapacity):
            value = getattr(self.capacity, f.name)
            if value is None or int(value) != value or value < 1:
                raise InputError(f"EngineConfig.capacity.{f.name} must be a positive integer, got {value!r}")
        if self.max_detections is not None and not 1 <= self.max_detections <= self.max_proposals:
            raise InputError(
                f"EngineConfig.max_detections must be in [1, max_proposals={self.max_proposals}], "
                f"got {self.max_detections}")
        if self.proposer.max_proposals != self.max_proposals:
            object.__setattr__(self, "proposer",
                               dataclasses.replace(self.proposer, max_proposals=self.max_proposals))

    # -- presets -------------------------------------------------------------------------------------
    @classmethod
    def paper(cls, **overrides) -> "EngineConfig":
        """The paper's behaviour (the default): one-view fields, grasps from the particle filter."""
        return cls(**overrides)

    @classmethod
    def sim_benchmark(cls, **overrides) -> "EngineConfig":
        """What the demo and the grasp benchmark run: the simulator's depth proposer and shape
        completion with fits that may stretch the scan (``docs/presets.md`` says why)."""
        kw = dict(
            # Sim objects stand >= 2 cm apart on a flat table: depth alone separates them, and a
            # pan's inner floor lies a few mm above the table (the default drops it).
            proposer=DepthProposerConfig(min_height=0.003, colour_edge=2.0, depth_jump=0.05, merge_distance=0.01),
            # A second instance of other proportions is fitted by stretching the scan by up to 20 %.
            shape=ShapeCompletion(register=RegisterConfig(scale_range=0.2)),
        )
        kw.update(overrides)
        return cls(**kw)

    @classmethod
    def for_featurizer(cls, featurizer, **overrides) -> "EngineConfig":
        """:meth:`paper` with the featurizer's crop and patch grid (``overrides`` set the rest)."""
        return cls(**overrides).with_grid_of(featurizer)

    def with_grid_of(self, featurizer) -> "EngineConfig":
        """This config with ``featurizer``'s crop size, patch size and stride."""
        fields = dataclasses.replace(self.fields, patch_size=int(featurizer.patch_size), stride=int(featurizer.stride))
        return dataclasses.replace(self, crop_size=int(featurizer.image_size), fields=fields)

    def replace(self, **changes) -> "EngineConfig":
        """``dataclasses.replace`` (a new config; this one is frozen)."""
        return dataclasses.replace(self, **changes)

    # -- derived -------------------------------------------------------------------------------------
    @property
    def grid(self) -> tuple[int, int, int]:
        """(crop_size, patch_size, stride): what the featurizer must use."""
        return self.crop_size, self.fields.patch_size, self.fields.stride

    @property
    def detections(self) -> int:
        """Slots that get fields and grasps (static)."""
        return self.max_proposals if self.max_detections is None else self.max_detections
