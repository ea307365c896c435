"""`vimex eval coco`: the recognition protocol of paper section 7 (Tables 1 and 3)."""

import json
import os

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from vimex_jax import datasets
from vimex_jax.cli import main
from vimex_jax.evaluation import coco
from vimex_jax.features.registry import make_featurizer
from vimex_jax.recognition import topk
from vimex_jax.recognition.source import ArraySource
from vimex_jax.recognition.store import NegativeStore

SIZE = 56  # crop side: a 4 x 4 patch grid keeps the transports tiny

# Three categories, each its own shape and colour (RGB).
CATEGORIES = [
    {"id": 3, "name": "red disc", "supercategory": "shape"},
    {"id": 7, "name": "green bar", "supercategory": "shape"},
    {"id": 9, "name": "blue triangle", "supercategory": "shape"},
]
COLOURS = {3: (220, 30, 30), 7: (30, 200, 40), 9: (40, 60, 230)}


def _draw(cat: int, canvas: np.ndarray, rng) -> np.ndarray:
    h, w = canvas.shape[:2]
    m = np.zeros((h, w), np.uint8)
    cx, cy = int(rng.integers(25, w - 25)), int(rng.integers(25, h - 25))
    r = int(rng.integers(10, 18))
    if cat == 3:
        cv2.circle(m, (cx, cy), r, 1, -1)
    elif cat == 7:
        cv2.rectangle(m, (cx - r, cy - r // 3), (cx + r, cy + r // 3), 1, -1)
    else:
        pts = np.array([[cx, cy - r], [cx - r, cy + r], [cx + r, cy + r]], np.int32)
        cv2.fillPoly(m, [pts], 1)
    jitter = rng.integers(-20, 20, 3)
    canvas[m > 0] = np.clip(np.asarray(COLOURS[cat]) + jitter, 0, 255)
    return m.astype(bool)


def write_coco(root, per_category: int = 8, seed: int = 0):
    """A COCO instances file with two objects per image (polygons and RLE masks)."""
    rng = np.random.default_rng(seed)
    img_dir = os.path.join(root, "images")
    os.makedirs(img_dir, exist_ok=True)
    cats = [c["id"] for c in CATEGORIES for _ in range(per_category)]
    rng.shuffle(cats)
    images, anns = [], []
    for img_id, pair in enumerate(np.reshape(cats, (-1, 2)), start=1):
        canvas = (rng.random((90, 120, 3)) * 60 + 90).astype(np.uint8)
        masks = []
        for cat in pair:
            m = _draw(int(cat), canvas, rng)
            for prev in masks:
                m &= ~prev
            masks.append(m)
        name = f"{img_id:04d}.png"
        cv2.imwrite(os.path.join(img_dir, name), cv2.cvtColor(canvas, cv2.COLOR_RGB2BGR))
        images.append({"id": img_id, "file_name": name, "height": 90, "width": 120})
        for cat, m in zip(pair, masks):
            ys, xs = np.nonzero(m)
            box = [float(xs.min()), float(ys.min()), float(xs.max() - xs.min() + 1), float(ys.max() - ys.min() + 1)]
            if len(anns) % 2:
                rle = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
                seg = {"size": rle["size"], "counts": rle["counts"].decode()}
            else:
                contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                seg = [c.reshape(-1).astype(float).tolist() for c in contours if len(c) >= 3]
            anns.append({"id": 100 + len(anns), "image_id": img_id, "category_id": int(cat), "segmentation": seg,
                         "area": float(m.sum()), "bbox": box, "iscrowd": 0})
    path = os.path.join(root, "instances.json")
    with open(path, "w") as f:
        json.dump({"images": images, "annotations": anns, "categories": CATEGORIES}, f)
    return path, img_dir


@pytest.fixture(scope="module")
def coco_run(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("coco"))
    ann, imgs = write_coco(root)
    out = os.path.join(root, "out")
    argv = ["eval", "coco", "--annotations", ann, "--images", imgs, "--image-size", str(SIZE),
            "--draws", "7", "--n", "1,3", "--k", "3", "--knn-k", "1", "--test", "3", "--out", out, "--quiet"]
    assert main(argv) == 0
    with open(os.path.join(out, "report.json")) as f:
        report = json.load(f)
    return root, ann, imgs, out, argv, report


def test_cli_runs_the_protocol_and_reports_its_size(coco_run):
    _, _, _, out, _, report = coco_run
    assert [c["name"] for c in report["categories"]] == ["red disc", "green bar", "blue triangle"]
    for cat in report["categories"]:
        assert cat["instances"] == 8
        # min(--test, 8 // 2) held-out positives and as many negatives; the rest is the pool.
        assert cat["test_positives"] == cat["test_negatives"] == 3
        assert cat["exemplar_pool"] == 5
        assert set(cat["results"]) == {"1", "3"}
        for res in cat["results"].values():
            assert res["draws"] == 7
            assert res["k"] == {"mean": 3.0, "min": 3, "max": 3}
            # Balanced test set: accuracy is the mean of the two rates.
            for rule in ("any_top_k", "knn"):
                r = res[rule]
                assert r["mean"] == pytest.approx((r["tpr"] + r["tnr"]) / 2)
    assert report["average"]["3"]["categories"] == 3 and report["average"]["3"]["draws"] == 7
    # Distinct colours and shapes: any-top-K recognises them; plain 1-NN with one exemplar
    # against a larger negative set cannot do better than any-top-3 with three.
    assert report["average"]["3"]["any_top_k"]["mean"] >= 0.8
    assert report["average"]["3"]["any_top_k"]["mean"] >= report["average"]["1"]["knn"]["mean"]
    md = open(os.path.join(out, "tables.md")).read()
    assert "Table 1" in md and "Table 3" in md and "| red disc |" in md and "N=3" in md
    png = cv2.imread(os.path.join(out, "accuracy_vs_n.png"))
    assert png is not None and png.shape == (600, 900, 3) and (png < 250).any()


def test_store_is_reused_and_results_are_reproducible(coco_run):
    root, _, _, out, argv, report = coco_run
    store_dir = os.path.join(out, "store")
    manifest = os.path.join(store_dir, "manifest.json")
    before = os.stat(manifest).st_mtime_ns
    out2 = os.path.join(root, "out2")
    argv2 = [a if a != out else out2 for a in argv] + ["--store", store_dir]
    assert main(argv2) == 0
    assert os.stat(manifest).st_mtime_ns == before  # nothing featurized or rewritten
    report2 = json.load(open(os.path.join(out2, "report.json")))
    assert report2["categories"] == report["categories"]
    assert not os.path.exists(os.path.join(out2, "store"))


def test_crops_follow_section_7(coco_run):
    _, ann, imgs, out, _, _ = coco_run
    items = datasets.CocoInstances(ann, imgs)
    store = NegativeStore.open(os.path.join(out, "store"))
    featurizer = make_featurizer("classical", image_size=SIZE)
    for i in (0, 3):  # a polygon and an RLE instance
        image, mask = items.load(i)
        crop, tf = coco.instance_crop(items, i, SIZE)
        assert crop.shape == (SIZE, SIZE, 3)
        canvas, cmask = datasets.to_canvas(image, mask, 2 * SIZE)
        assert (canvas[~cmask] == 0).all()  # background removed
        ys, xs = np.nonzero(cmask)
        lo = np.array([xs.min(), ys.min()], float)
        hi = np.array([xs.max() + 1, ys.max() + 1], float)
        side = (hi - lo).max()
        assert tf.scale == pytest.approx(SIZE / side)  # tight square, resized to SIZE
        box = (np.stack([lo, hi]) - tf.offset) * tf.scale
        longer = int(np.argmax(hi - lo))
        assert box[:, longer] == pytest.approx([0.0, SIZE], abs=1e-3)  # touches both edges
        assert box[:, 1 - longer].mean() == pytest.approx(SIZE / 2, abs=1e-3)  # centred
        # Far from the object the crop is black.
        far = cv2.dilate(cmask.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
        grid = (np.stack(np.meshgrid(np.arange(SIZE), np.arange(SIZE)), -1) + 0.5) / tf.scale + tf.offset
        gx, gy = np.clip(grid.astype(int), 0, 2 * SIZE - 1).transpose(2, 0, 1)
        assert (crop[far[gy, gx]] == 0).all()
        # The store holds exactly this crop's descriptors.
        row = int(np.flatnonzero(store.ids == items.ids[i])[0])
        want = featurizer(crop[None])
        np.testing.assert_allclose(store.global_chunk(row, row + 1)[0], np.asarray(want.glb[0]), atol=2e-3)


def _hand_source():
    """Unit 2-D descriptors at angles, one patch each: d = -max(0, cos)·cos, by hand."""
    deg = np.array([0, 10, 55, 60, 90, 80, 120], float)
    v = np.stack([np.cos(np.radians(deg)), np.sin(np.radians(deg))], -1).astype(np.float32)
    return ArraySource(v, v[:, None, :])


# e (exemplar, 0°); test positives p1 10°, p2 55°; negatives n1 60°, n2 90°; test negatives q1 80°, q2 120°.
HAND = dict(queries=[1, 2, 5, 6], truth=[True, True, False, False], pool=[0], excluded=[0, 1, 2, 5, 6])


@pytest.mark.parametrize(
    "k, knn_k, any_acc, knn_acc",
    [
        # K=1: p1 nearest is e (cos²10° > cos²50°) ✓; p2 has n1, n2 nearer than e ✗; q1, q2 ✓.
        (1, 1, 0.75, 0.75),
        # K=3: p2 now positive ✓, but q1 (e after n2, n1) and q2 (e at d=0 after n2, n1) turn
        # positive ✗. Majority of 3: every query has one positive neighbour of three → negative.
        (3, 3, 0.5, 0.5),
    ],
)
def test_hand_computed_accuracy(k, knn_k, any_acc, knn_acc):
    src = _hand_source()
    table = coco.query_table(src, HAND["queries"], HAND["truth"], HAND["pool"], HAND["excluded"], max(k, knn_k))
    assert table.neg_d.shape == (4, max(k, knn_k))
    truth = np.asarray(HAND["truth"])
    any_l = coco.any_top_k_labels(table.neg_d, table.pos_d, k)
    knn_l = coco.knn_labels(table.neg_d, table.pos_d, knn_k)
    assert np.mean(any_l == truth) == any_acc
    assert np.mean(knn_l == truth) == knn_acc
    if k == 1:
        assert any_l.tolist() == [True, False, False, False]
    # p1's distance to e, by hand.
    assert table.pos_d[0, 0] == pytest.approx(-np.cos(np.radians(10)) ** 2, abs=1e-5)


def _random_source(seed=0, m=36, p=4, d=8):
    rng = np.random.default_rng(seed)
    labels = np.repeat([0, 1, 2], m // 3)
    centres = rng.normal(size=(3, d))
    z = centres[labels][:, None, :] * 0.6 + rng.normal(size=(m, p, d)) + 0.8
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    g = z.mean(1)
    g /= np.linalg.norm(g, axis=-1, keepdims=True)
    return ArraySource(g.astype(np.float32), z.astype(np.float32)), labels


def test_draws_from_the_table_equal_the_exact_search():
    src, labels = _random_source()
    split = coco.category_split(labels, 1, 5, np.random.default_rng(3))
    k, knn_k = 4, 3
    table = coco.query_table(src, split.queries, split.truth, split.pool, split.excluded, k)
    rng = np.random.default_rng(5)
    for n in (1, 3, 6):
        ex = rng.choice(len(split.pool), size=n, replace=False)
        pos = ArraySource.from_source(src, split.pool[ex])
        got_any = coco.any_top_k_labels(table.neg_d, table.pos_d[:, ex], k)
        got_knn = coco.knn_labels(table.neg_d, table.pos_d[:, ex], knn_k)
        for t, q in enumerate(split.queries):
            qg, qz = src.global_chunk(q, q + 1)[0], src.spatial([q])[0]
            ref = topk.classify(qg, qz, pos, src, k, exclude=split.excluded)
            assert got_any[t] == ref.label
            ref_knn = topk.classify(qg, qz, pos, src, knn_k, topk.SearchConfig(rule="majority"),
                                    exclude=split.excluded)
            assert got_knn[t] == ref_knn.label


def test_split_never_lets_a_test_crop_be_a_negative():
    _, labels = _random_source()
    split = coco.category_split(labels, 2, 100, np.random.default_rng(0))
    t = int(split.truth.sum())
    assert t == 6 and len(split.queries) == 12  # min(100, 12 // 2)
    assert (labels[split.queries[:t]] == 2).all() and (labels[split.queries[t:]] != 2).all()
    assert np.isin(split.queries, split.excluded).all() and np.isin(split.pool, split.excluded).all()
    negatives = np.setdiff1d(np.arange(len(labels)), split.excluded)
    assert (labels[negatives] != 2).all() and len(negatives) == 24 - 6


def test_evaluate_counts_draws_and_skips_infeasible_n():
    src, labels = _random_source()
    cfg = coco.CocoEvalConfig(ns=(1, 2, 50), draws=4, k=3, test_per_category=4)
    report = coco.evaluate(src, labels, {0: "a", 1: "b", 2: "c"}, cfg, progress=False).to_json()
    for cat in report["categories"]:
        assert {n: r["draws"] for n, r in cat["results"].items()} == {"1": 4, "2": 4}
        assert "50" in cat["skipped"]
    assert "50" not in report["average"]


def test_cross_validated_k_comes_from_the_grid():
    src, labels = _random_source(m=24)
    cfg = coco.CocoEvalConfig(ns=(1, 3), draws=2, k=2, cross_validate=True, k_grid=(1, 4), cv_negatives=4,
                              test_per_category=3)
    res = coco.evaluate_category(src, labels, 0, "a", cfg)
    assert set(res.per_n[3]["k"].tolist()) <= {1, 4}
    assert res.per_n[1]["k"].tolist() == [2, 2]  # N = 1: no leave-one-out, --k is used


def test_bad_input_is_a_user_error(tmp_path, capsys):
    assert main(["eval", "coco", "--annotations", str(tmp_path / "nope.json"), "--images", str(tmp_path),
                 "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", "coco", "--annotations", "a", "--images", "b", "--out", str(tmp_path / "o"),
                 "--draws", "0"]) == 2
    assert "--draws" in capsys.readouterr().err
