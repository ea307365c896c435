"""Where a registration starts: rotations spread evenly over SO(3), and the scan standing on its
steadiest sides (:func:`scan_rest_sides`) for an object that rests on the table.

An object on a table rests on one of a few sides. Starting the fit there, turned about the
table's normal, puts a start near the truth with a quarter of the blind starts
(``RegisterConfig.rest_starts``; ``benchmarks/register.md``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float
from scipy.spatial import ConvexHull, QhullError

from vimex_jax.geometry import se3

if TYPE_CHECKING:
    from vimex_jax.geometry.register import ShapeModel


def start_rotations(count: int) -> np.ndarray:
    """(count, 3, 3) rotations spread evenly over SO(3): the super-Fibonacci spiral of unit
    quaternions (Alexa 2022), deterministic and low-discrepancy. It covers SO(3) about as
    closely with 384 rotations as uniform random draws do with 768 (the farthest rotation from
    the set: about 30° against 34°), so fewer starts leave no wider gaps."""
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041  # psi: the real root of psi^4 = psi + 4
    s = np.arange(count) + 0.5
    r, big_r = np.sqrt(s / count), np.sqrt(1.0 - s / count)
    alpha, beta = 2.0 * np.pi * s / phi, 2.0 * np.pi * s / psi
    x, y, z, w = r * np.sin(alpha), r * np.cos(alpha), big_r * np.sin(beta), big_r * np.cos(beta)
    rot = np.stack(
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
         2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
         2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1
    )
    return rot.reshape(count, 3, 3).astype(np.float32)


REST_SIDES = 8  # the stable sides a resting scan is started on (RegisterConfig.rest_starts)
_REST_CONTACT = 0.0015  # m: samples this close to a side's plane touch the table
_REST_AREA = 1e-4  # m²: hull planes smaller than this are not sides
_REST_APART = float(np.cos(np.radians(20.0)))  # sides closer than 20° count as one


class RestSides(NamedTuple):
    """The sides a scan can stand on (:func:`scan_rest_sides`), in its own frame.

    down:  (R, 3) each side's outward unit normal: the direction that points down when the
           scan rests on it.
    found: (R,) whether the side exists (a scan may stand on fewer than R).
    """

    down: Float[Array, "R 3"]
    found: Bool[Array, "R"]


def support_polygon(points2d: np.ndarray, foot: np.ndarray) -> tuple[float, float]:
    """Area of the 2D convex hull of ``points2d`` (what a side stands on) and the signed
    distance of ``foot`` inside it (negative outside); (0, -inf) when the points span no area."""
    try:
        hull = ConvexHull(points2d)
    except QhullError:  # fewer than three points off one line: an edge or a point
        return 0.0, -np.inf
    return float(hull.volume), float(-(hull.equations[:, :2] @ foot + hull.equations[:, 2]).max())


def scan_rest_sides(model: ShapeModel, count: int = REST_SIDES) -> RestSides:
    """The ``count`` steadiest sides a scan can stand on (:class:`RestSides`, NumPy, host).

    A side is a plane of the samples' convex hull (its coplanar facets together). Resting on
    it, the scan touches the table with the samples within ``_REST_CONTACT`` of that plane, and
    stands when the foot of the samples' centroid (the surface's, which stands for the mass's)
    lies inside their outline; its distance from the border, the margin, says how steadily (a
    bottle's base has its radius, the bottle on its flank half a flank's width). The steadiest
    are taken in turn, each at least 20° from those before. Computed once per scan (10–30 ms),
    as the task's arrays keep it, not in every fit."""
    valid = np.asarray(model.valid, bool)
    pts = np.asarray(model.points, np.float64)[valid]
    w = np.asarray(model.areas, np.float64)[valid]
    down = np.zeros((count, 3), np.float32)
    found = np.zeros(count, bool)
    try:
        hull = ConvexHull(pts)
    except (QhullError, ValueError):  # too few samples, or all in one plane
        return RestSides(down, found)
    centroid = (w @ pts) / max(w.sum(), 1e-12)
    eq = hull.equations  # (F, 4): outward unit normal, offset
    a, b, c = (pts[hull.simplices[:, i]] for i in range(3))
    tri_area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    sides = []  # (margin, normal)
    taken = np.zeros(len(eq), bool)
    for f in np.argsort(-tri_area):  # the broadest facet first gathers its plane's others
        if taken[f]:
            continue
        normal, offset = eq[f, :3], eq[f, 3]
        same = (eq[:, :3] @ normal > 1 - 1e-4) & (np.abs(eq[:, 3] - offset) < _REST_CONTACT)
        taken |= same
        if tri_area[same].sum() < _REST_AREA:  # a sliver of a rounded surface: no side to stand on
            continue
        on = pts @ normal + offset > -_REST_CONTACT
        e1 = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        basis = np.stack([e1, np.cross(normal, e1)], axis=1)
        margin = support_polygon(pts[on] @ basis, centroid @ basis)[1] if on.sum() >= 3 else -np.inf
        if margin > 0:
            sides.append((margin, normal))
    chosen: list[np.ndarray] = []
    for margin, normal in sorted(sides, key=lambda x: -x[0]):
        if len(chosen) == count:
            break
        if all(normal @ n <= _REST_APART for n in chosen):
            chosen.append(normal)
    down[: len(chosen)] = np.asarray(chosen, np.float32).reshape(-1, 3)
    found[: len(chosen)] = True
    return RestSides(down, found)


def _turn_onto(a: Float[Array, "3"], b: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The smallest rotation taking unit ``a`` onto unit ``b`` (a half turn about an axis
    across ``a`` when they are opposite)."""
    axis = jnp.cross(a, b)
    sin, cos = jnp.linalg.norm(axis), jnp.dot(a, b)
    other = jnp.where(jnp.abs(a[0]) < 0.9, jnp.array([1.0, 0.0, 0.0]), jnp.array([0.0, 1.0, 0.0]))
    across = jnp.cross(a, other)
    axis = jnp.where(sin > 1e-6, axis / jnp.maximum(sin, 1e-12), across / jnp.linalg.norm(across))
    return se3.rotation_about_axis(axis, jnp.arctan2(sin, cos))


def rest_starts(sides: RestSides, up: Float[Array, "3"], count: int) -> tuple[Float[Array, "K 3 3"], Bool[Array, "K"]]:
    """``count`` start rotations (model → camera) of a scan resting on a plane whose normal is
    ``up`` (camera frame, unit): each of its ``sides`` facing down, turned in ``count / R``
    even steps about ``up``; and whether each start's side exists."""
    down, found = sides
    sides = jnp.where(found[:, None], down, jnp.array([0.0, 0.0, 1.0]))  # a missing side: any unit vector
    turns = count // sides.shape[0]
    angles = 2.0 * np.pi * np.arange(turns) / turns
    onto = jax.vmap(lambda d: _turn_onto(d, -up))(sides)  # (R, 3, 3)
    spin = jax.vmap(lambda a: se3.rotation_about_axis(up, a))(jnp.asarray(angles, jnp.float32))  # (T, 3, 3)
    rots = jnp.einsum("tij,rjk->rtik", spin, onto).reshape(-1, 3, 3)
    return rots, jnp.repeat(found, turns)
