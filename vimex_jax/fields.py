"""Part and metadata probability fields over an object's voxel box (paper sections 5.2, 5.3).

:class:`ObjectField` is what the grasp routines read; the functions that build it from an RGB-D
scene follow below.

Scene descriptors off the patch grid. A voxel on the surface takes the descriptor at its
pixel: the bilinear sample ``f(x)`` of the crop's patch grid (``camera.sample_grid``) at the
pixel's grid coordinate. Bilinear sampling is linear, so every inner product ``a · f(x)`` is the
bilinear sample of the inner products ``a · z`` at the patches. The fields therefore score the
h·w patches once (one matmul) and interpolate scores, never materialising (X·Y·Z, D) arrays.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int8

from vimex_jax.errors import InputError
from vimex_jax.features import preprocess
from vimex_jax.geometry import camera, register, voxels
from vimex_jax.geometry.register import InsideGrid, Registration, ShapeModel
from vimex_jax.geometry.voxels import VoxelGrid
from vimex_jax.memory import Memory


class ObjectField(NamedTuple):
    """Everything the affordance routines need about one object, on a fixed (X, Y, Z) grid.

    grid:      the voxel grid (camera frame, metres).
    state:     (X, Y, Z) int8, ``voxels.NULL`` / ``SURFACE`` / ``OCCLUDED``.
    normals:   (X, Y, Z, 3) unit outward surface normals (towards the camera side) at surface
               voxels, zero elsewhere.
    part_prob: (N, X, Y, Z) ``p[A(x) = A_n]`` for the N parts (section 5.2); 0 on null voxels.
    part_sat:  (N, X+1, Y+1, Z+1) summed-area tables of ``part_prob * voxel volume``, so
               ``voxels.box_sum`` gives ``∫_V p dx`` in m³.
    metadata:  (X, Y, Z, R) expected metadata under ``p[R(x) = R_i]`` (section 5.3) on surface
               voxels, 0 elsewhere; for grasping R = 1, the antipodal distance in metres.
    valid:     () whether this slot holds an object (False for padding in the engine).
    completed: () whether the hidden side is known (:func:`complete_field`): then every
               OCCLUDED voxel is solid and the hidden empty space is NULL; otherwise OCCLUDED
               means "behind the seen surface", solid or not.
    """

    grid: VoxelGrid
    state: Int8[Array, "X Y Z"]
    normals: Float[Array, "X Y Z 3"]
    part_prob: Float[Array, "N X Y Z"]
    part_sat: Float[Array, "N X1 Y1 Z1"]
    metadata: Float[Array, "X Y Z R"]
    valid: Bool[Array, ""]
    completed: Bool[Array, ""] = False


class PartSet(NamedTuple):
    """N annotated parts (section 4), padded.

    means: (N, D) mean annotation descriptor ``mean(A_n)`` (not renormalised).
    c_A:   (N,) ``c_A,n`` from the negative-set statistics.
    valid: (N,) False for padding; padded parts get probability 0 and no share of the softmax.
    """

    means: Float[Array, "N D"]
    c_A: Float[Array, "N"]
    valid: Bool[Array, "N"]


@dataclasses.dataclass(frozen=True)
class FieldConfig:
    """Static settings of :func:`object_field`.

    voxels:       grid shape, depth tolerance and box margins.
    patch_size, stride: the featurizer's patch geometry (crop pixel → patch grid).
    memory_chunk: records per step of the streamed metadata softmax.
    surface_block: surface voxels scored together; the metadata softmax runs only over surface
                  voxels, ``surface_block`` at a time, so memory use is (surface_block,
                  memory_chunk) floats whatever the grid and memory sizes, and the work scales
                  with the number of surface voxels (a few percent of the grid), not X·Y·Z.
    metadata_scale: β in ``p[R(x) = R_i] = softmax_i(β z_i · f(x))``. Section 5.3 writes
                  β = 1; with unit-length descriptors the logits then lie in [-1, 1] and over
                  hundreds of records the softmax is nearly uniform, so the expected metadata is
                  about the memory's mean whatever the query. A larger β makes it the
                  nearest records' metadata, which is what the section's "increasing function
                  of the nearest-neighbor descriptor similarity" needs to mean something.
    """

    voxels: voxels.VoxelConfig = voxels.VoxelConfig()
    patch_size: int = 14
    stride: int = 14
    memory_chunk: int = 1024
    surface_block: int = 1024
    metadata_scale: float = 1.0

    def __post_init__(self):
        sizes = (self.patch_size, self.stride, self.memory_chunk, self.surface_block)
        if min(sizes) < 1:
            raise InputError(
                f"FieldConfig patch_size, stride, memory_chunk and surface_block must be positive, got {sizes}"
            )
        if not self.metadata_scale > 0:
            raise InputError(f"FieldConfig.metadata_scale must be > 0, got {self.metadata_scale}")


def part_softmax(
    scores: Float[Array, "... N"], parts: PartSet, c_mean: Float[Array, ""]
) -> Float[Array, "... N"]:
    """``p_n = exp(c_n) / (exp(c_mean) + Σ_k exp(c_k))`` over the valid parts (section 5.2),
    in log space; padded parts get 0."""
    lo = jnp.finfo(scores.dtype).min
    c = jnp.where(parts.valid, scores, lo)
    log_z = jnp.logaddexp(c_mean, jax.nn.logsumexp(c, axis=-1, keepdims=True))
    return jnp.where(parts.valid, jnp.exp(c - log_z), 0.0)


def _check_parts(parts: PartSet, dim: int) -> None:
    n = parts.means.shape[0]
    if parts.means.ndim != 2 or parts.means.shape[1] != dim:
        raise InputError(f"parts.means must have shape (N, {dim}) to match the descriptors, got {parts.means.shape}")
    if parts.c_A.shape != (n,) or parts.valid.shape != (n,):
        raise InputError(f"parts.c_A and parts.valid must have shape ({n},), got {parts.c_A.shape}, {parts.valid.shape}")


@jax.jit
def part_probability_2d(
    spatial: Float[Array, "h w D"], parts: PartSet, c_mean: Float[Array, ""]
) -> Float[Array, "N h w"]:
    """Part probabilities of every patch of one image, every patch treated as surface: heatmaps
    and the 2-D (PartImageNet) protocol. Raises ``InputError`` on mismatched sizes."""
    if spatial.ndim != 3:
        raise InputError(f"spatial must have shape (h, w, D), got {spatial.shape}")
    _check_parts(parts, spatial.shape[-1])
    return jnp.moveaxis(part_softmax(spatial @ parts.means.T, parts, c_mean), -1, 0)


def _streamed_expectation(
    logits_fn: Callable[[Array], Array], memory: Memory, chunk: int, n_queries: int
) -> Float[Array, "Q R"]:
    """``Σ_i softmax_i(logits) R_i`` over valid records, streamed over fixed-size record chunks
    with a running max, normaliser and weighted sum (online softmax). ``logits_fn`` maps a
    (C, D) chunk of descriptors to (Q, C) logits. Queries with no valid record get 0."""
    m_rec, d = memory.descriptors.shape
    r = memory.metadata.shape[1]
    if m_rec == 0:
        return jnp.zeros((n_queries, r), jnp.float32)
    chunk = min(chunk, m_rec)
    pad = -m_rec % chunk
    desc = jnp.pad(memory.descriptors, ((0, pad), (0, 0))).reshape(-1, chunk, d)
    meta = jnp.pad(memory.metadata, ((0, pad), (0, 0))).reshape(-1, chunk, r)
    valid = jnp.pad(memory.valid, (0, pad)).reshape(-1, chunk)
    lo = jnp.finfo(jnp.float32).min

    def step(carry, xs):
        run_max, run_sum, run_wsum = carry
        z, rr, ok = xs
        s = logits_fn(z)
        new_max = jnp.maximum(run_max, jnp.max(jnp.where(ok, s, lo), axis=-1))
        e = jnp.where(ok, jnp.exp(s - new_max[:, None]), 0.0)
        decay = jnp.exp(run_max - new_max)
        return (new_max, run_sum * decay + e.sum(-1), run_wsum * decay[:, None] + e @ rr), None

    init = (
        jnp.full((n_queries,), lo, jnp.float32),
        jnp.zeros((n_queries,), jnp.float32),
        jnp.zeros((n_queries, r), jnp.float32),
    )
    (_, total, wsum), _ = jax.lax.scan(step, init, (desc, meta, valid))
    return jnp.where(total[:, None] > 0, wsum / jnp.maximum(total, 1e-30)[:, None], 0.0)


def _surface_metadata(
    spatial: Float[Array, "h w D"],
    grid_xy: Float[Array, "V 2"],
    surface: Bool[Array, "V"],
    memory: Memory,
    config: FieldConfig,
) -> Float[Array, "V R"]:
    """Expected metadata at the surface voxels (0 elsewhere), ``config.surface_block`` voxels
    at a time. A while loop visits only as many blocks as there are surface voxels; under vmap
    it runs the batch's largest count, masked."""
    n_vox = grid_xy.shape[0]
    r = memory.metadata.shape[1]
    block = min(config.surface_block, n_vox)
    n_blocks = -(-n_vox // block)
    order = jnp.argsort(~surface, stable=True)  # surface voxels first
    order = jnp.pad(order, (0, n_blocks * block - n_vox))
    count = jnp.sum(surface)

    def body(carry):
        b, out = carry
        ids = jax.lax.dynamic_slice(order, (b * block,), (block,))
        xy = grid_xy[ids]
        meta = _streamed_expectation(
            lambda z: config.metadata_scale * camera.sample_grid(spatial @ z.T, xy), memory, config.memory_chunk, block
        )
        slot_ok = b * block + jnp.arange(block) < count
        # Each surface voxel sits in exactly one valid slot; the other slots add 0.
        return b + 1, out.at[ids].add(jnp.where(slot_ok[:, None], meta, 0.0))

    init = (jnp.zeros((), jnp.int32), jnp.zeros((n_vox, r), jnp.float32))
    _, out = jax.lax.while_loop(lambda c: c[0] * block < count, body, init)
    return out


@functools.partial(jax.jit, static_argnames=("chunk",))
def expected_metadata(
    queries: Float[Array, "Q D"], memory: Memory, chunk: int = 1024, scale: float | Array = 1.0
) -> Float[Array, "Q R"]:
    """Expected metadata under ``p[R = R_i] = softmax_i(scale · z_i · q)`` for each query
    descriptor (section 5.3; ``scale`` is :attr:`FieldConfig.metadata_scale`, traced), streamed
    over ``chunk`` records at a time. Raises ``InputError`` when the descriptor sizes differ."""
    if queries.ndim != 2 or queries.shape[1] != memory.descriptors.shape[1]:
        raise InputError(
            f"queries must have shape (Q, {memory.descriptors.shape[1]}) to match the memory, got {queries.shape}"
        )
    return _streamed_expectation(lambda z: scale * (queries @ z.T), memory, chunk, queries.shape[0])


@functools.partial(jax.jit, static_argnames=("config",))
def object_field(
    depth: Float[Array, "H W"],
    mask: Bool[Array, "H W"],
    intr: camera.CameraIntrinsics,
    spatial: Float[Array, "h w D"],
    crop_transform: preprocess.CropTransform,
    parts: PartSet,
    memory: Memory,
    c_mean: Float[Array, ""],
    config: FieldConfig = FieldConfig(),
) -> ObjectField:
    """The whole :class:`ObjectField` of one object (sections 5.2, 5.3).

    depth: (H, W) metres, 0 or NaN missing; mask: (H, W) the object's mask; intr: the scene
    camera; spatial: (h, w, D) descriptors of the object's crop and ``crop_transform`` the
    transform that made it (from ``Featurizer.describe``); parts, memory, c_mean from the task.
    The box is the masked points' box plus ``config.voxels`` margins; voxels are classified by
    depth; part probabilities follow section 5.2 (occluded voxels use ``c_A``, null ones are 0);
    the metadata is the expectation of ``memory.metadata`` on surface voxels. ``valid`` is False
    when the mask holds no valid depth (then every voxel is null). Fixed shapes; vmap over
    objects with ``in_axes=(None, 0, None, 0, 0, None, None, None)``.
    Raises ``InputError`` at trace time for mismatched sizes.
    """
    camera.check_image_size(intr, depth, "depth")
    camera.check_image_size(intr, mask, "mask")
    if spatial.ndim != 3:
        raise InputError(f"spatial must have shape (h, w, D), got {spatial.shape}")
    dim = spatial.shape[-1]
    _check_parts(parts, dim)
    if memory.descriptors.shape[1] != dim:
        raise InputError(f"memory descriptors have size {memory.descriptors.shape[1]}, the scene's {dim}")
    vc = config.voxels
    shape = vc.shape
    depth = depth.astype(jnp.float32)
    points = camera.backproject(depth, intr, mask)
    box = camera.object_box(points, vc.depth_margin, vc.margin)
    grid = voxels.make_grid(box.lo, box.hi, shape)
    valid = box.nonempty & crop_transform.valid

    view = voxels.view_voxels(grid, shape, depth, mask, intr)
    state = jnp.where(valid, voxels.voxel_states(view, vc.tolerance(grid)), voxels.NULL).astype(jnp.int8)
    surface = state == voxels.SURFACE

    img_normals, normal_ok = camera.depth_normals(points)
    normals = jnp.where(
        (surface & normal_ok[view.row, view.col])[..., None], img_normals[view.row, view.col], 0.0
    )

    gxy = camera.pixel_to_grid(crop_transform, view.uv, config.patch_size, config.stride)
    scores = camera.sample_grid(spatial @ parts.means.T, gxy)
    c = jnp.where(surface[..., None], scores, parts.c_A)
    prob = jnp.where((state != voxels.NULL)[..., None], part_softmax(c, parts, c_mean), 0.0)
    part_prob = jnp.moveaxis(prob, -1, 0)
    part_sat = jax.vmap(voxels.summed_area_table)(part_prob * jnp.prod(grid.voxel_size))

    meta = _surface_metadata(spatial, gxy.reshape(-1, 2), surface.reshape(-1), memory, config)
    metadata = meta.reshape(*shape, -1)
    return ObjectField(grid, state, normals, part_prob, part_sat, metadata, valid, jnp.zeros((), bool))


def complete_field(field: ObjectField, model: ShapeModel | InsideGrid, registration: Registration) -> ObjectField:
    """The field with its hidden side filled in from a registered scan (``geometry.register``):
    OCCLUDED voxels outside the posed model become NULL (empty space behind the object), the
    rest stay OCCLUDED and are now known to be solid (``completed`` True). A registration that
    failed (``ok`` False) leaves the field as it was. Part probabilities of the emptied voxels
    are 0, as on any NULL voxel. ``model``: the scan's samples (the winding number summed over
    them, :func:`~vimex_jax.geometry.register.inside_model`) or its tabulated winding number
    (:class:`~vimex_jax.geometry.register.InsideGrid`, one lookup per voxel; the engine's)."""
    shape = field.state.shape
    centres = voxels.voxel_centers(field.grid, shape).reshape(-1, 3)
    test = register.inside_grid if isinstance(model, InsideGrid) else register.inside_model
    solid = test(model, registration.pose, centres, scale=registration.scale).reshape(shape)
    use = registration.ok & field.valid
    emptied = use & (field.state == voxels.OCCLUDED) & ~solid
    part_prob = jnp.where(emptied[None], 0.0, field.part_prob)
    return field._replace(
        state=jnp.where(emptied, voxels.NULL, field.state).astype(field.state.dtype),
        part_prob=part_prob,
        part_sat=jax.vmap(voxels.summed_area_table)(part_prob * jnp.prod(field.grid.voxel_size)),
        completed=use,
    )


def scan_sample_parts(
    model: ShapeModel, descriptors: Float[Array, "S D"], seen: Bool[Array, "S"], parts: PartSet,
    c_mean: Float[Array, ""], chunk: int = 512,
) -> Float[Array, "N S"]:
    """``p[A = A_n]`` of every scan sample (N, S): :func:`part_softmax` of the descriptors the
    task's posed photos gave the ``seen`` samples; a sample no photo saw takes the
    probabilities of the nearest seen one (the scan's parts are contiguous regions of its
    surface). Padding and a scan with no seen sample get the softmax of their (zero)
    descriptors."""
    prob = part_softmax(descriptors @ parts.means.T, parts, c_mean)  # (S, N)
    known = seen & model.valid
    n = model.points.shape[0]
    if n == 0:
        return prob.T
    pad = -n % chunk
    blocks = jnp.pad(model.points, ((0, pad), (0, 0))).reshape(-1, chunk, 3)
    sq = jnp.sum(model.points**2, axis=1)

    def nearest(block):
        d2 = jnp.sum(block**2, axis=1)[:, None] - 2.0 * block @ model.points.T + sq[None]
        return jnp.argmin(jnp.where(known[None], d2, jnp.inf), axis=1)

    source = jax.lax.map(nearest, blocks).reshape(-1)[:n]
    filled = jnp.where((known | ~jnp.any(known))[:, None], prob, prob[source])
    return filled.T


def scan_parts(
    field: ObjectField,
    model: ShapeModel,
    sample_prob: Float[Array, "S N"],
    seen: Bool[Array, "S"],
    registration: Registration,
    radius: float = 0.005,
    weight: float = 1.0,
) -> ObjectField:
    """The field's part probabilities with the registered scan's parts multiplied in.

    ``sample_prob`` are the scan samples' ``p[A = A_n]`` (:func:`part_softmax` of the
    descriptors the scan's posed photos gave them, ``TaskDescription.set_shape``); the
    remainder ``1 − Σ_n p_n`` is "none of the parts". ``seen`` marks the samples a photo saw.
    Each voxel not NULL reads the scan as the mean over the posed samples within ``radius``
    (a cube) of its centre, and takes the product of both readings, normalised over the parts
    and "none": ``p_n ∝ p_field,n · p_scan,n^weight``. On SURFACE voxels these are two
    observations of one place (the scene's descriptors and the exemplars'); on OCCLUDED voxels
    the field's reading is the ``c_A`` prior, so the scan's labels fill in the hidden side. A
    voxel with no seen sample in reach, or a failed registration (``ok`` False), keeps its
    probabilities. ``part_sat`` is rebuilt. ``radius`` (metres): 5 mm reaches the voxels a few
    millimetres off the surface and leaves the far side of a 1 cm gap alone; ``weight`` 1
    weighs the scan as the view, 0 leaves the field as it was.

    This matters most for an instance coloured otherwise than the exemplars: its own
    descriptors match the parts' means badly, while the fitted scan still says which part is
    where.
    """
    n_vox = field.state.size
    placed, _ = register.place(model, registration.pose, registration.scale)
    outcomes = jnp.concatenate([sample_prob, 1.0 - jnp.sum(sample_prob, axis=1, keepdims=True)], axis=1)
    near_mass, near = _near_sums(field, placed, outcomes, seen & model.valid, radius)
    p_scan = near_mass / jnp.maximum(near, 1e-12)[:, None]

    p_field = jnp.moveaxis(field.part_prob, 0, -1).reshape(n_vox, -1)
    p_field = jnp.concatenate([p_field, 1.0 - jnp.sum(p_field, axis=1, keepdims=True)], axis=1)
    fused = p_field * jnp.maximum(p_scan, 0.0) ** weight
    total = jnp.sum(fused, axis=1, keepdims=True)
    use = (registration.ok & field.valid & (near > 0.5) & (field.state.reshape(-1) != voxels.NULL)
           & (total[:, 0] > 0))
    prob = jnp.where(use[:, None], fused[:, :-1] / jnp.maximum(total, 1e-30), p_field[:, :-1])
    part_prob = jnp.moveaxis(prob.reshape(*field.state.shape, -1), -1, 0)
    return field._replace(
        part_prob=part_prob,
        part_sat=jax.vmap(voxels.summed_area_table)(part_prob * jnp.prod(field.grid.voxel_size)),
    )


def _near_sums(field: ObjectField, placed: Float[Array, "S 3"], rows: Float[Array, "S C"], counted: Bool[Array, "S"],
               radius: float) -> tuple[Float[Array, "V C"], Float[Array, "V"]]:
    """Per voxel of ``field`` (flattened, V): the sums of ``rows`` over the ``counted`` samples
    at ``placed`` whose voxels lie within ``radius`` (a cube) of its centre, and how many those
    are; the reading of :func:`scan_parts`. Samples are binned to
    their voxels and the cube summed on summed-area tables."""
    shape = field.state.shape
    grid = field.grid
    idx = jnp.floor((placed - grid.origin) / grid.voxel_size).astype(jnp.int32)
    dims = jnp.asarray(shape)
    weight = (counted & jnp.all((idx >= 0) & (idx < dims), axis=1)).astype(jnp.float32)
    flat = jnp.ravel_multi_index(tuple(jnp.clip(idx, 0, dims - 1).T), shape, mode="clip")
    stacked = jnp.concatenate([rows, jnp.ones_like(rows[:, :1])], axis=1) * weight[:, None]
    mass = jnp.zeros((field.state.size, stacked.shape[1])).at[flat].add(stacked)
    mass_sat = jax.vmap(voxels.summed_area_table)(jnp.moveaxis(mass, -1, 0).reshape(-1, *shape))
    half = jnp.full((3,), radius, jnp.float32)
    centres = voxels.voxel_centers(grid, shape).reshape(-1, 3)
    near = jax.vmap(lambda c: jax.vmap(lambda t: voxels.box_sum(t, grid, c, half))(mass_sat))(centres)
    return near[:, :-1], near[:, -1]
