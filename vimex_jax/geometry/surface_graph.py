"""Distances along a sampled surface: a k-nearest-neighbour graph over surface samples and
multi-source geodesic distances on it (host-side NumPy and SciPy).

Two samples are joined when they are near in space (within ``max_edge`` sample spacings) and
their outward normals do not oppose (``n_i · n_j > min_normal_cos``). The second condition
keeps the graph on one sheet where two surfaces pass close by: the top and the bottom of a 2 mm
spatula blade, a mug's inner and outer wall, a handle facing the body across a narrow gap —
their normals point away from each other, so a path between them has to go round the rim, as
a path along the surface does. A box's faces meet at 90° (``n_i · n_j = 0``) and stay joined.

Parts of an object meet at concave creases (the minima rule: Hoffman and Richards, "Parts of
recognition", Cognition 1984), so an edge over a concave fold may be made to cost more
(``concave_cost``), and distances from one part's samples then stay short up to its borders.

Distances are in metres; the sample spacing (:func:`sample_spacing`) is what "near" and "a few
samples" mean, so the same settings serve a small and a large scan of the same sample count.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from jaxtyping import Float
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree

from vimex_jax.errors import InputError


#: Edges every sample keeps to its nearest joinable neighbours, even beyond ``max_edge``.
MIN_DEGREE = 6


def sample_spacing(points: Float[np.ndarray, "S 3"]) -> float:
    """The samples' typical spacing, metres: the median distance from a sample to its nearest
    other sample (coincident duplicates ignored). Raises InputError for fewer than two distinct
    samples."""
    pts = np.asarray(points, np.float64)
    if len(pts) < 2:
        raise InputError(f"sample_spacing needs at least two samples, got {len(pts)}")
    d, _ = cKDTree(pts).query(pts, k=min(len(pts), 4))
    d = d[:, 1:]
    nearest = np.where(d > 0, d, np.inf).min(axis=1)
    nearest = nearest[np.isfinite(nearest)]
    if not len(nearest):
        raise InputError("sample_spacing: all samples coincide")
    return float(np.median(nearest))


def surface_graph(
    points: Float[np.ndarray, "S 3"],
    normals: Float[np.ndarray, "S 3"],
    spacing: float,
    neighbours: int = 24,
    max_edge: float = 3.0,
    min_normal_cos: float = -0.5,
    concave_cost: float = 0.0,
) -> csr_matrix:
    """The samples' surface graph: a symmetric (S, S) sparse matrix of edge lengths (metres)
    joining each sample to those of its ``neighbours`` nearest that lie within ``max_edge`` ×
    ``spacing`` and whose unit normals meet ``n_i · n_j > min_normal_cos`` (module doc), and
    to its :data:`MIN_DEGREE` nearest such ones within twice that. ``normals`` are normalised
    here.

    An edge over a concave fold is made longer by ``concave_cost`` × ``spacing`` × its fold:
    the larger of the two samples' heights above the other's tangent plane, over the edge's
    length (0 on a flat or convex surface; about half the angle turned on a smooth concave
    one; near 1 over a right-angled concave crease). Taking the larger of the two, not their
    sum, also sees the crease where two overlapping solids cut each other: a sample on a
    knob's side and one on the lid face buried inside the knob lie flat to the lid's plane but
    the knob's sample stands high above it."""
    pts = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    k = min(int(neighbours) + 1, len(pts))
    d, j = cKDTree(pts).query(pts, k=k, distance_upper_bound=2 * max_edge * spacing)
    i = np.repeat(np.arange(len(pts)), k).reshape(len(pts), k)
    ok = np.isfinite(d) & (j != i) & (j < len(pts))
    ok[ok] = np.einsum("ek,ek->e", n[i[ok]], n[j[ok]]) > min_normal_cos
    # Random samples leave gaps: a sample whose neighbours all lie beyond max_edge still keeps
    # its nearest few (up to twice as far), so no sample is cut off where its sheet goes on.
    nearest = np.cumsum(ok, axis=1) <= MIN_DEGREE
    keep = ok & ((d <= max_edge * spacing) | nearest)
    # Each pair once (it is found from both ends), then both directions.
    a, b = np.minimum(i[keep], j[keep]), np.maximum(i[keep], j[keep])
    _, first = np.unique(a * len(pts) + b, return_index=True)
    a, b, d = a[first], b[first], d[keep][first]
    e = (pts[b] - pts[a]) / np.maximum(d, 1e-30)[:, None]
    fold = np.maximum(0.0, np.maximum(np.einsum("ek,ek->e", n[a], e), -np.einsum("ek,ek->e", n[b], e)))
    # Coincident samples get a tiny positive length: a stored 0 would read as no edge.
    w = np.maximum(d + concave_cost * spacing * fold, 1e-9 * spacing)
    return csr_matrix((np.concatenate([w, w]), (np.concatenate([a, b]), np.concatenate([b, a]))),
                      shape=(len(pts), len(pts)))


def geodesic_distances(
    graph: csr_matrix,
    points: Float[np.ndarray, "S 3"],
    sources: Sequence[Float[np.ndarray, "K 3"]],
    attach: float,
) -> Float[np.ndarray, "N S"]:
    """Distance along the graph (metres) from each source set to every sample, (N, S).

    ``sources[n]`` (K_n, 3) are points on or near the surface; each is attached to every sample
    within ``attach`` metres of it, at their Euclidean distance, and the distance of a sample
    from set n is the shortest attached start plus the graph path from there. A set with no
    point within ``attach`` of a sample (or no point at all) and samples not connected to one
    get ``inf``."""
    pts = np.asarray(points, np.float64)
    s = len(pts)
    tree = cKDTree(pts)
    rows, cols, lengths = [], [], []
    for n, q in enumerate(sources):
        q = np.asarray(q, np.float64).reshape(-1, 3)
        if not len(q):
            continue
        near = tree.query_ball_point(q, attach)
        idx = np.unique(np.concatenate([np.asarray(a, np.int64) for a in near]))
        if not len(idx):
            continue
        # The shortest attachment of each reached sample over the set's points.
        dist, _ = cKDTree(q).query(pts[idx])
        rows.append(np.full(len(idx), s + n))
        cols.append(idx)
        lengths.append(np.maximum(dist, 1e-12))
    out = np.full((len(sources), s), np.inf)
    if not rows:
        return out
    # One virtual start node per set, with edges out of it only (directed), so no path passes
    # from one set's start into another's.
    g = graph.tocoo()
    row = np.concatenate([g.row, *rows])
    col = np.concatenate([g.col, *cols])
    data = np.concatenate([g.data, *lengths])
    full = csr_matrix((data, (row, col)), shape=(s + len(sources), s + len(sources)))
    starts = np.unique(np.concatenate(rows))
    dist = dijkstra(full, directed=True, indices=starts)
    out[starts - s] = dist[:, :s]
    return out
