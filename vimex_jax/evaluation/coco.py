"""COCO object recognition, the protocol of paper section 7, Tables 1 and 3.

COCO becomes a classification dataset: every instance mask gives one crop — background removed,
tight square around the mask, resized to the featurizer's size (``instance_crop``) — and its
label is the instance's category. The crops are featurized once into a negative store
(``recognition.build``; a later run with the same ``--store`` reuses it).

What is classified, for each category c (fixed per category by the seed, shared by all N and
draws, so the spread over draws is the spread over exemplar choices, as in Table 1):

- test positives: ``t = min(test_per_category, |c| // 2)`` instances of c, held out;
- test negatives: ``t`` instances of other categories drawn uniformly over instances, held out;
- exemplar pool: the other instances of c; each draw takes N of them as D_pos;
- D_neg: every instance of another category that is not a test negative. Instances of c never
  serve as negatives, and no test image is ever a candidate neighbour of itself.

Accuracy is the fraction of the ``2t`` test crops labelled correctly (balanced: it equals the
mean of the true-positive and true-negative rates). Rules: any-top-K (positive iff a positive
exemplar is among the K nearest, K fixed or cross-validated per draw with ``choose_k``) and
plain K-NN (positive iff more than half of the ``knn_k`` nearest are exemplars).

Reusing distances. A test crop's neighbours among D_neg do not depend on the draw, so for every
test crop the ``K_max`` nearest negatives are found once per category with the exact search
(``topk.classify`` with no positives); its distance to each crop of the exemplar pool is then
solved once — except where the lower bounds (appearance, then row/column transport) prove the
crop farther than the ``K_max``-th negative, so it can never be among the K nearest. Every draw
is then index arithmetic over these tables, and gives the same labels as running
``topk.classify`` with the draw's exemplars (tested); ties follow ``topk``: at equal distance a
positive precedes a negative, positives among themselves by their order in the draw.
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple, Sequence

import numpy as np
from jaxtyping import Bool, Float, Int

from vimex_jax import datasets
from vimex_jax.errors import InputError
from vimex_jax.features import preprocess
from vimex_jax.recognition import topk
from vimex_jax.recognition.source import ArraySource, DescriptorSource, source_weights

PAPER_NS = (1, 5, 10, 25, 50, 100)


@dataclasses.dataclass(frozen=True)
class CocoEvalConfig:
    """The recognition protocol's settings.

    ns: exemplar counts N (Table 1 rows). draws: random draws of the N exemplars per category
    and N (paper: 1000). k: K of any-top-K (Table 3: 100). knn_k: K of the plain K-NN majority
    vote (the paper does not state it; its N = 1 K-NN accuracy, 58.6 %, is above the 50 % a
    majority of 100 allows, so a small K; default 1, the nearest-neighbour rule).
    cross_validate: choose K per draw with ``topk.choose_k`` over ``k_grid`` (leave-one-out over
    the exemplars and ``cv_negatives`` held-out negatives; needs N >= 2, N = 1 uses ``k``).
    test_per_category: held-out positives (and as many negatives) per category.
    seed: all randomness (test split, draws) derives from it. search: the exact search.
    """

    ns: tuple[int, ...] = PAPER_NS
    draws: int = 1000
    k: int = 100
    knn_k: int = 1
    cross_validate: bool = False
    k_grid: tuple[int, ...] = (1, 2, 5, 10, 25, 50, 100, 200)
    cv_negatives: int = 100
    test_per_category: int = 100
    seed: int = 0
    search: topk.SearchConfig = topk.SearchConfig()

    def __post_init__(self):
        for name in ("draws", "k", "knn_k", "cv_negatives", "test_per_category"):
            if getattr(self, name) < 1:
                raise InputError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if not self.ns or min(self.ns) < 1:
            raise InputError(f"--n must list positive exemplar counts, got {list(self.ns)}")
        if not self.k_grid or min(self.k_grid) < 1:
            raise InputError(f"the K grid must list positive Ks, got {list(self.k_grid)}")

    @property
    def k_max(self) -> int:
        """Nearest negatives kept per test crop: enough for every K any rule may use."""
        ks = [self.k, self.knn_k] + (list(self.k_grid) if self.cross_validate else [])
        return int(max(ks))


def instance_crop(items: datasets.CocoInstances, i: int, size: int, canvas: int | None = None):
    """The section 7 crop of instance ``i`` exactly as the store build makes it.

    ``datasets.to_canvas`` (cut to the mask's box, background zeroed, centred on a black canvas
    of side ``canvas``, default ``2 * size``) then ``preprocess.crop_square`` (tight square
    around the mask, antialiased resize to ``size``). Returns ((size, size, 3) float RGB in
    [0, 1], its CropTransform from canvas pixels) as NumPy arrays.
    """
    import jax.numpy as jnp

    image, mask = items.load(int(i))
    img, m = datasets.to_canvas(image, mask, canvas or 2 * size)
    crop, tf = preprocess.crop_square(jnp.asarray(img), jnp.asarray(m), size)
    return np.asarray(crop), preprocess.CropTransform(*(np.asarray(x) for x in tf))


# -- distance tables -----------------------------------------------------------------------------


class QueryTable(NamedTuple):
    """What every draw of one category needs (see the module docstring).

    queries:  (T,) store indices of the test crops, positives first.
    truth:    (T,) bool, True for test positives.
    neg_d:    (T, K_max) float64 distances to the nearest negatives, ascending (+inf past the
              number of negatives).
    pool:     (C,) store indices of the exemplar pool.
    pos_d:    (T, C) float64 d(test crop, pool crop); +inf where the bounds prove it larger
              than ``neg_d[:, -1]`` (such a crop is never among the K_max nearest).
    excluded: (E,) store indices that are never candidates (category c and test negatives).
    solves:   Sinkhorn solves spent building the table.
    exact:    every solve's marginal error was within the search slack.
    """

    queries: Int[np.ndarray, " T"]
    truth: Bool[np.ndarray, " T"]
    neg_d: Float[np.ndarray, "T K"]
    pool: Int[np.ndarray, " C"]
    pos_d: Float[np.ndarray, "T C"]
    excluded: Int[np.ndarray, " E"]
    solves: int
    exact: bool


def _gather_globals(source: DescriptorSource, idx: np.ndarray, block: int) -> np.ndarray:
    """(len(idx), D) float32 global descriptors of ``idx``, read in contiguous blocks."""
    idx = np.asarray(idx, np.int64)
    out = np.empty((len(idx), source.dim), np.float32)
    order = np.argsort(idx, kind="stable")
    sorted_idx = idx[order]
    for start in range(0, len(source), block):
        lo, hi = np.searchsorted(sorted_idx, [start, start + block])
        if hi > lo:
            rows = np.asarray(source.global_chunk(start, min(start + block, len(source))), np.float32)
            out[order[lo:hi]] = rows[sorted_idx[lo:hi] - start]
    return out


def _subset(source: DescriptorSource, idx: np.ndarray, name: str) -> ArraySource:
    return ArraySource.from_source(source, np.asarray(idx, np.int64), name=name)


def query_table(
    source: DescriptorSource,
    queries: Int[np.ndarray, " T"],
    truth: Bool[np.ndarray, " T"],
    pool: Int[np.ndarray, " C"],
    excluded: Int[np.ndarray, " E"],
    k_max: int,
    search: topk.SearchConfig = topk.SearchConfig(),
) -> QueryTable:
    """Distances of test crops to their ``k_max`` nearest negatives and to the exemplar pool.

    source: all crops (store or ArraySource); queries/pool/excluded: indices into it. The
    negatives are the crops not in ``excluded`` (which must contain the queries and the pool).
    Raises InputError when a query or a pool crop is a candidate negative.
    """
    queries = np.asarray(queries, np.int64)
    pool = np.asarray(pool, np.int64)
    excluded = np.unique(np.asarray(excluded, np.int64))
    if not (np.isin(queries, excluded).all() and np.isin(pool, excluded).all()):
        raise InputError("every test crop and exemplar-pool crop must be excluded from the negatives")
    cfg = dataclasses.replace(search, shortcut=False, rule="any")
    empty = ArraySource(np.zeros((0, source.dim), np.float32), np.zeros((0, source.num_patches, source.dim), np.float32))
    q = _subset(source, queries, "test crops")
    qg = q.global_chunk(0, len(q))
    qz = q.spatial(np.arange(len(q)))
    qw = q.weights(np.arange(len(q)))
    dec = topk.classify_batch(qg, qz, empty, source, k_max, cfg, query_weights=qw, exclude=excluded)
    neg_d = np.asarray(dec.distances, np.float64)
    solves = int(np.sum(dec.num_solves))
    exact = bool(np.all(dec.exact))

    # Only the pool's global descriptors are held; spatial ones are fetched for the crops that
    # survive the bounds (a COCO category can hold 10^5 crops).
    pool_glb = _gather_globals(source, pool, cfg.global_chunk)
    # The same jitted matmul as the search's global stage, so ties resolve identically; it
    # reads only global descriptors, hence the placeholder spatial ones.
    pool_view = ArraySource(pool_glb, np.zeros((len(pool), 1, source.dim), np.float32), name="exemplar pool")
    s_all = np.asarray(topk.appearance_scores(qg, pool_view, cfg.global_chunk), np.float64)
    pos_d = np.full((len(queries), len(pool)), np.inf)
    for t in range(len(queries)):
        tau = neg_d[t, -1]
        s = s_all[t]
        # s <= 0 means d = 0 exactly (topk's convention): no solve.
        pos_d[t, s <= 0] = 0.0
        live = np.flatnonzero((s > 0) & (-s - cfg.slack <= tau))
        if not len(live):
            continue
        solver = topk.ChunkSolver(qz[t], qw[t], cfg)
        pz = np.asarray(source.spatial(pool[live]), np.float32)
        pw = source_weights(source, pool[live])
        bound = s[live] * solver.bounds(pz, pw)
        keep = bound - cfg.slack <= tau
        live, pz, pw = live[keep], pz[keep], pw[keep]
        for c in range(0, len(live), cfg.chunk):
            sel = slice(c, c + cfg.chunk)
            pos_d[t, live[sel]] = s[live[sel]] * solver.solve(pz[sel], pw[sel])
        solves += solver.solves
        exact &= solver.max_error <= cfg.slack
    return QueryTable(queries, np.asarray(truth, bool), neg_d, pool, pos_d, excluded, solves, exact)


def any_top_k_labels(neg_d: Float[np.ndarray, "T K"], pos_d: Float[np.ndarray, "T N"], k: int) -> np.ndarray:
    """Any-top-K labels: fewer than K negatives strictly nearer than the nearest positive.

    neg_d: ascending nearest-negative distances (at least K columns); pos_d: distances to the
    draw's exemplars. Equals ``topk.classify(...).label`` (a positive wins a tie).
    """
    if neg_d.shape[1] < k:
        raise InputError(f"K={k} needs at least {k} nearest negatives per query, the table has {neg_d.shape[1]}")
    best = pos_d.min(axis=1) if pos_d.shape[1] else np.full(len(pos_d), np.inf)
    rank = np.sum(neg_d[:, :k] < best[:, None], axis=1)
    return (rank < k) & (pos_d.shape[1] > 0)


def knn_labels(neg_d: Float[np.ndarray, "T K"], pos_d: Float[np.ndarray, "T N"], k: int) -> np.ndarray:
    """Plain K-NN: positive iff more than K/2 of the K nearest of D_pos ∪ D_neg are exemplars.

    Positives are ordered by distance, then by their order in the draw (stable sort), and
    precede negatives at equal distance, as in ``topk``; the j-th nearest positive then sits at
    position ``j + #{negatives strictly nearer}``.
    """
    if neg_d.shape[1] < k:
        raise InputError(f"K={k} needs at least {k} nearest negatives per query, the table has {neg_d.shape[1]}")
    p = np.sort(pos_d, axis=1, kind="stable")
    nearer = np.stack([np.searchsorted(row, prow, side="left") for row, prow in zip(neg_d, p)]) if len(p) else p
    position = np.arange(p.shape[1])[None, :] + nearer
    return np.sum(position < k, axis=1) * 2 > k


# -- the protocol --------------------------------------------------------------------------------


class Split(NamedTuple):
    """One category's fixed split: test crops (positives first), exemplar pool, exclusions."""

    queries: np.ndarray
    truth: np.ndarray
    pool: np.ndarray
    excluded: np.ndarray


def category_split(labels: Int[np.ndarray, " M"], category: int, test: int, rng: np.random.Generator) -> Split | None:
    """The split of ``category`` (module docstring); None when it has fewer than 2 crops or no
    other category exists."""
    mine = np.flatnonzero(labels == category)
    other = np.flatnonzero(labels != category)
    t = min(test, len(mine) // 2, len(other))
    if t < 1:
        return None
    perm = rng.permutation(mine)
    test_pos, pool = np.sort(perm[:t]), np.sort(perm[t:])
    test_neg = np.sort(rng.choice(other, size=t, replace=False))
    queries = np.concatenate([test_pos, test_neg])
    truth = np.concatenate([np.ones(t, bool), np.zeros(t, bool)])
    return Split(queries, truth, pool, np.union1d(mine, test_neg))


def _summary(acc: np.ndarray, tpr: np.ndarray, tnr: np.ndarray) -> dict:
    return {"mean": float(acc.mean()), "std": float(acc.std()), "tpr": float(tpr.mean()), "tnr": float(tnr.mean())}


def _rates(labels: np.ndarray, truth: np.ndarray) -> tuple[float, float, float]:
    correct = labels == truth
    return float(correct.mean()), float(correct[truth].mean()), float(correct[~truth].mean())


class CategoryResult(NamedTuple):
    """One category's results: per N, accuracies of every draw for both rules."""

    category_id: int
    name: str
    instances: int
    test_positives: int
    pool: int
    solves: int
    exact: bool
    per_n: dict  # n -> {"any": (draws, 3) acc/tpr/tnr, "knn": (draws, 3), "k": (draws,)}
    skipped: dict  # n -> reason


def evaluate_category(
    source: DescriptorSource,
    labels: Int[np.ndarray, " M"],
    category: int,
    name: str,
    config: CocoEvalConfig,
) -> CategoryResult | None:
    """Every N and draw of one category; None when the category cannot be evaluated."""
    seq = np.random.SeedSequence([config.seed, int(category) & 0x7FFFFFFF])
    split_rng, draw_seq = [np.random.default_rng(s) for s in seq.spawn(2)]
    split = category_split(labels, category, config.test_per_category, split_rng)
    if split is None:
        return None
    table = query_table(source, split.queries, split.truth, split.pool, split.excluded, config.k_max, config.search)
    per_n, skipped = {}, {}
    for n in config.ns:
        if n > len(split.pool):
            skipped[n] = f"only {len(split.pool)} exemplars left after holding out the test crops"
            continue
        rng = np.random.default_rng(np.random.SeedSequence([config.seed, int(category) & 0x7FFFFFFF, n]))
        any_r = np.empty((config.draws, 3))
        knn_r = np.empty((config.draws, 3))
        ks = np.empty(config.draws, np.int64)
        for r in range(config.draws):
            ex = rng.choice(len(split.pool), size=n, replace=False)
            k = config.k
            if config.cross_validate and n >= 2:
                k = _cross_validated_k(source, split, ex, config, int(rng.integers(2**31)))
            pd = table.pos_d[:, ex]
            any_r[r] = _rates(any_top_k_labels(table.neg_d, pd, k), table.truth)
            knn_r[r] = _rates(knn_labels(table.neg_d, pd, config.knn_k), table.truth)
            ks[r] = k
        per_n[n] = {"any": any_r, "knn": knn_r, "k": ks}
    return CategoryResult(int(category), name, int(np.sum(labels == category)), int(split.truth.sum()),
                          len(split.pool), table.solves, table.exact, per_n, skipped)


def _cross_validated_k(source, split: Split, ex: np.ndarray, config: CocoEvalConfig, seed: int) -> int:
    positives = _subset(source, split.pool[ex], "exemplars")
    curve = topk.choose_k(positives, source, config.k_grid, config.search, config.cv_negatives, seed,
                          exclude=split.excluded)
    return curve.best_k


class CocoReport(NamedTuple):
    """The whole evaluation; ``to_json()`` is what ``report.json`` holds."""

    config: CocoEvalConfig
    categories: list
    instances: int
    seconds: float
    extra: dict

    def to_json(self) -> dict:
        cfg = self.config
        cats = []
        for c in self.categories:
            results = {}
            for n, r in c.per_n.items():
                results[str(n)] = {
                    "n": n,
                    "draws": int(len(r["k"])),
                    "any_top_k": _summary(*r["any"].T),
                    "knn": _summary(*r["knn"].T),
                    "k": {"mean": float(r["k"].mean()), "min": int(r["k"].min()), "max": int(r["k"].max())},
                }
            cats.append({
                "id": c.category_id, "name": c.name, "instances": c.instances,
                "test_positives": c.test_positives, "test_negatives": c.test_positives,
                "exemplar_pool": c.pool, "solves": c.solves, "exact": c.exact,
                "results": results, "skipped": {str(n): why for n, why in c.skipped.items()},
            })
        average = {}
        for n in cfg.ns:
            have = [c for c in self.categories if n in c.per_n]
            if not have:
                continue
            # Draw r of every category averaged: the spread of the category-mean accuracy.
            entry = {"categories": len(have), "draws": cfg.draws}
            for key, rule in (("any", "any_top_k"), ("knn", "knn")):
                per_draw = np.mean([c.per_n[n][key] for c in have], axis=0)
                entry[rule] = _summary(*per_draw.T)
            average[str(n)] = entry
        return {
            "protocol": "coco-recognition",
            "paper": "section 7, Tables 1 and 3",
            "config": {
                "ns": list(cfg.ns), "draws": cfg.draws, "k": cfg.k, "knn_k": cfg.knn_k,
                "cross_validate": cfg.cross_validate, "k_grid": list(cfg.k_grid),
                "cv_negatives": cfg.cv_negatives, "test_per_category": cfg.test_per_category,
                "seed": cfg.seed, "k_max": cfg.k_max,
            },
            "dataset": {"instances": self.instances, "categories_evaluated": len(self.categories)},
            "categories": cats,
            "average": average,
            "seconds": self.seconds,
            **self.extra,
        }


def evaluate(
    source: DescriptorSource,
    labels: Int[np.ndarray, " M"],
    names: dict[int, str],
    config: CocoEvalConfig = CocoEvalConfig(),
    progress: bool = True,
    extra: dict | None = None,
) -> CocoReport:
    """The recognition protocol over every category of ``labels`` (section 7, Tables 1, 3).

    source: descriptors of all crops (the store built from the COCO file, or any
    DescriptorSource); labels: (M,) category id of each crop; names: category id → name.
    Categories with fewer than two crops are left out. Raises InputError on a size mismatch.
    """
    labels = np.asarray(labels, np.int64)
    if labels.shape != (len(source),):
        raise InputError(f"labels must have one entry per crop ({len(source)}), got shape {labels.shape}")
    from tqdm import tqdm

    t0 = time.perf_counter()
    cats = []
    for cid in tqdm(sorted(set(labels.tolist())), desc="categories", disable=not progress):
        res = evaluate_category(source, labels, cid, names.get(cid, str(cid)), config)
        if res is not None:
            cats.append(res)
    return CocoReport(config, cats, len(source), time.perf_counter() - t0, dict(extra or {}))


def open_or_build_store(
    annotations: str,
    images: str,
    featurizer,
    store_dir: str,
    limit: int | None = None,
    batch: int = 32,
    progress: bool = True,
):
    """(store, labels, names, items) of a COCO file: the store is built on first use and
    reused afterwards ("featurize once"); a store built from other annotations, another
    ``--limit`` or another featurizer raises MismatchError (from ``build_store``)."""
    from vimex_jax.recognition import build
    from vimex_jax.recognition.store import NegativeStore

    items = datasets.CocoInstances(annotations, images, limit=limit)
    result = build.build_store(items, featurizer, store_dir, build.BuildConfig(batch=batch), progress=progress)
    store = NegativeStore.open(result.path)
    cat_of = {a: items.coco.anns[int(a)]["category_id"] for a in items.ids}
    labels = np.asarray([cat_of[int(a)] for a in store.ids], np.int64)
    names = {int(c["id"]): c["name"] for c in items.coco.loadCats(items.coco.getCatIds())}
    return store, labels, names, items


def check_ns(ns: Sequence[int]) -> tuple[int, ...]:
    ns = tuple(sorted(set(int(n) for n in ns)))
    if not ns or ns[0] < 1:
        raise InputError(f"--n must list positive exemplar counts, got {list(ns)}")
    return ns


__all__ = [
    "CocoEvalConfig", "CocoReport", "CategoryResult", "QueryTable", "Split", "any_top_k_labels",
    "category_split", "evaluate", "evaluate_category", "instance_crop", "knn_labels",
    "open_or_build_store", "query_table",
]
