"""Jam spreading (paper A.4.2): a new affordance written as a sampler plus a log-density.

The robot should put a knife on the bread where there is jam and draw it in a straight line to
where there is none. The user annotates two parts, ``jam+`` and ``jam-``, on one photo; at run
time the fields give ``p[A(x) = jam±]`` over the slice of bread. The decision variables are the
start, middle and end of a line, ``x1, x2, x3``; the loss asks for

  i)   A(x1) = jam+,   ii)  A(x3) = jam-,
  iii) x1, x2, x3 on the object surface,   iv) ‖x1 - x3‖ as large as possible,

read as the density ``p[A(x1)=jam+] · p[A(x3)=jam-] · exp(length_weight · ‖x1 - x3‖)`` times the
surface indicators. The Monte-Carlo routine draws two random surface points and takes their
midpoint. Run it from the repository root (vimex_jax installed, or with ``PYTHONPATH=.``)::

    PYTHONPATH=. python examples/jam_spreading.py --particles 4096 --seed 0

It builds a synthetic slice of bread seen from above (left half jam+, right half jam-), infers
the line and prints the best few. ``slab_field`` is also what ``tests/test_affordance.py`` uses.
"""

from __future__ import annotations

import argparse
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from vimex_jax.fields import ObjectField
from vimex_jax.geometry import voxels
from vimex_jax.grasp.affordance import Affordance, part_prob_at, run_affordance, sample_state_point, state_at

JAM_PLUS = 0
JAM_MINUS = 1


class Line(NamedTuple):
    """Start, middle and end of the knife's stroke, (3,) metres each, camera frame."""

    x1: Float[Array, "3"]
    x2: Float[Array, "3"]
    x3: Float[Array, "3"]


class JamContext(NamedTuple):
    """Which parts are jam+ / jam-, and how strongly a longer stroke is preferred (1/m)."""

    jam_plus: Int[Array, ""]
    jam_minus: Int[Array, ""]
    length_weight: Float[Array, ""]


def sample_line(key: PRNGKeyArray, field: ObjectField, context: JamContext) -> Line:
    """Two independent surface points and their midpoint."""
    k1, k3 = jax.random.split(key)
    x1 = sample_state_point(k1, field, voxels.SURFACE)
    x3 = sample_state_point(k3, field, voxels.SURFACE)
    return Line(x1, 0.5 * (x1 + x3), x3)


def line_log_density(field: ObjectField, context: JamContext, line: Line) -> Float[Array, ""]:
    """``log p[A(x1)=jam+] + log p[A(x3)=jam-] + length_weight · ‖x1 - x3‖``, ``-inf`` unless
    all three points are surface voxels (constraint iii)."""
    on_surface = jnp.all(jnp.stack([state_at(field, x) == voxels.SURFACE for x in line]))
    score = (
        jnp.log(part_prob_at(field, context.jam_plus, line.x1))
        + jnp.log(part_prob_at(field, context.jam_minus, line.x3))
        + context.length_weight * jnp.linalg.norm(line.x1 - line.x3)
    )
    return jnp.where(on_surface, score, -jnp.inf)


JAM_SPREADING = Affordance(sample_line, line_log_density, "jam spreading")


def slab_field(
    shape: tuple[int, int, int] = (32, 24, 8), voxel: float = 0.004, depth: float = 0.4
) -> ObjectField:
    """A slice of bread seen from above: one surface layer at ``depth`` metres (normals towards
    the camera), its body occluded behind it, empty space around. Left half (x < 0) is jam+
    (p = 0.9, jam- 0.05), right half jam- (p = 0.9, jam+ 0.05); a 1-voxel crust of empty space
    surrounds the slice, and occluded voxels carry the neutral 0.3 of section 5.2."""
    nx, ny, nz = shape
    origin = np.array([-0.5 * nx * voxel, -0.5 * ny * voxel, depth - 2 * voxel], np.float32)
    idx = np.stack(np.meshgrid(*(np.arange(n) for n in shape), indexing="ij"), axis=-1)
    x = origin[0] + (idx[..., 0] + 0.5) * voxel
    inside = (idx[..., 0] >= 1) & (idx[..., 0] < nx - 1) & (idx[..., 1] >= 1) & (idx[..., 1] < ny - 1)
    surface = inside & (idx[..., 2] == 2)
    occluded = inside & (idx[..., 2] > 2) & (idx[..., 2] < nz - 1)
    state = np.where(surface, voxels.SURFACE, np.where(occluded, voxels.OCCLUDED, voxels.NULL))
    normals = np.zeros((*shape, 3), np.float32)
    normals[surface] = (0.0, 0.0, -1.0)
    left = x < 0
    plus = np.where(surface, np.where(left, 0.9, 0.05), np.where(occluded, 0.3, 0.0))
    minus = np.where(surface, np.where(left, 0.05, 0.9), np.where(occluded, 0.3, 0.0))
    part_prob = jnp.asarray(np.stack([plus, minus]), jnp.float32)
    sat = jnp.stack([voxels.summed_area_table(p * voxel**3) for p in part_prob])
    return ObjectField(
        grid=voxels.VoxelGrid(jnp.asarray(origin), jnp.full(3, voxel, jnp.float32)),
        state=jnp.asarray(state, jnp.int8),
        normals=jnp.asarray(normals),
        part_prob=part_prob,
        part_sat=sat,
        metadata=jnp.zeros((*shape, 1), jnp.float32),
        valid=jnp.asarray(True),
    )


def default_context(length_weight: float = 20.0) -> JamContext:
    """jam+ = part 0, jam- = part 1; ``length_weight`` 20/m makes 5 cm of stroke worth a factor e."""
    return JamContext(jnp.int32(JAM_PLUS), jnp.int32(JAM_MINUS), jnp.float32(length_weight))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--particles", type=int, default=4096, help="particle count (default 4096)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    parser.add_argument("--top", type=int, default=3, help="how many best lines to print (default 3)")
    args = parser.parse_args(argv)

    field = slab_field()
    result = run_affordance(
        JAM_SPREADING, field, default_context(), jax.random.key(args.seed), args.particles, top_k=args.top
    )
    print(f"{args.particles} particles, {int(jnp.isfinite(result.log_weight).sum())} admissible")
    for rank, i in enumerate(np.asarray(result.best)):
        line = jax.tree.map(lambda a: np.asarray(a[i]), result.particles)
        print(
            f"#{rank + 1}: start {np.round(line.x1, 3)} -> end {np.round(line.x3, 3)} m, "
            f"length {np.linalg.norm(line.x1 - line.x3):.3f} m, weight {float(jnp.exp(result.log_weight[i])):.3g}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
