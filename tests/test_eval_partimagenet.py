"""`vimex eval partimagenet`: the part-localization protocol of paper section 7 (Tables 2, 4)."""

import json
import os

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from vimex_jax import datasets
from vimex_jax.cli import main
from vimex_jax.evaluation import partimagenet as pin
from vimex_jax.features.registry import make_featurizer
from vimex_jax.recognition import stats as stats_lib

SIZE = 56

# PartImageNet's style: part categories named "<Supercategory> <Part>", ids from 0.
PARTS = [
    {"id": 0, "name": "Bird Head", "supercategory": "Bird"},
    {"id": 1, "name": "Bird Body", "supercategory": "Bird"},
    {"id": 2, "name": "Car Body", "supercategory": "Car"},
    {"id": 3, "name": "Car Tier", "supercategory": "Car"},
    {"id": 4, "name": "Car Side Mirror", "supercategory": "Car"},  # never annotated
]


def _segmentation(m: np.ndarray, rle: bool):
    if rle:
        enc = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
        return {"size": enc["size"], "counts": enc["counts"].decode()}
    contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return [c.reshape(-1).astype(float).tolist() for c in contours if len(c) >= 3]


def write_parts(root, per_super: int = 5, seed: int = 0):
    """Object-centric images (64 x 96, non-square) with part masks: birds (yellow body, red
    head) and cars (blue body, two black tyres)."""
    rng = np.random.default_rng(seed)
    img_dir = os.path.join(root, "images")
    os.makedirs(img_dir, exist_ok=True)
    images, anns = [], []
    h, w = 64, 96
    for k in range(2 * per_super):
        img = (rng.random((h, w, 3)) * 40 + 120).astype(np.uint8)
        parts = {}
        cx, cy = int(rng.integers(40, 56)), int(rng.integers(28, 36))
        if k % 2 == 0:
            body = np.zeros((h, w), np.uint8)
            cv2.ellipse(body, (cx, cy), (22, 12), 0, 0, 360, 1, -1)
            head = np.zeros((h, w), np.uint8)
            cv2.circle(head, (cx + 26, cy - 10), 8, 1, -1)
            img[body > 0] = (230, 210, 40)
            img[head > 0] = (220, 20, 20)
            parts = {1: body & ~head, 0: head}
        else:
            body = np.zeros((h, w), np.uint8)
            cv2.rectangle(body, (cx - 30, cy - 12), (cx + 30, cy + 8), 1, -1)
            tyres = np.zeros((h, w), np.uint8)
            cv2.circle(tyres, (cx - 18, cy + 12), 7, 1, -1)
            cv2.circle(tyres, (cx + 18, cy + 12), 7, 1, -1)
            img[body > 0] = (30, 60, 220)
            img[tyres > 0] = (15, 15, 15)
            parts = {2: body & ~tyres, 3: tyres}
        name = f"{k:03d}.png"
        cv2.imwrite(os.path.join(img_dir, name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        images.append({"id": k, "file_name": name, "height": h, "width": w})
        for pid, m in parts.items():
            m = m.astype(bool)
            if pid == 3:  # the two tyres as two annotations of one part
                n, lab = cv2.connectedComponents(m.astype(np.uint8))
                pieces = [lab == j for j in range(1, n)]
            else:
                pieces = [m]
            for piece in pieces:
                ys, xs = np.nonzero(piece)
                anns.append({"id": len(anns), "image_id": k, "category_id": pid,
                             "segmentation": _segmentation(piece, rle=len(anns) % 2 == 1),
                             "area": float(piece.sum()), "iscrowd": 0,
                             "bbox": [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1), float(np.ptp(ys) + 1)]})
    path = os.path.join(root, "train.json")
    with open(path, "w") as f:
        json.dump({"images": images, "annotations": anns, "categories": PARTS}, f)
    return path, img_dir


@pytest.mark.slow  # the whole protocol in a subprocess; its pieces are tested below
def test_cli_runs_every_setting_and_reports_trials(tmp_path):
    ann, imgs = write_parts(str(tmp_path))
    out = str(tmp_path / "out")
    assert main(["eval", "partimagenet", "--annotations", ann, "--images", imgs, "--image-size", str(SIZE),
                 "--trials", "12", "--n", "2,3", "--strides", "14,7", "--out", out, "--quiet"]) == 0
    report = json.load(open(os.path.join(out, "report.json")))
    assert set(report["settings"]) == {"n2_s14", "n2_s7", "n3_s14", "n3_s7"}
    by_name = {p["name"]: p for p in report["parts"]}
    for name in ("Bird Head", "Bird Body", "Car Body", "Car Tier"):
        part = by_name[name]
        assert part["images"] == 5
        for key, r in part["results"].items():
            assert r["trials"] == 12 and 0 <= r["successes"] <= 12
            assert r["success_rate"] == r["successes"] / 12
    mirror = by_name["Car Side Mirror"]
    assert mirror["images"] == 0 and all(v is None for v in mirror["results"].values())
    assert report["settings"]["n2_s7"]["parts_evaluated"] == 4
    # Colour-distinct parts: localized nearly always at the dense stride.
    assert report["settings"]["n3_s7"]["average"] >= 0.75
    rates = [by_name[n]["results"]["n3_s7"]["success_rate"] for n in ("Bird Head", "Bird Body", "Car Body", "Car Tier")]
    assert report["settings"]["n3_s7"]["average"] == pytest.approx(np.mean(rates))
    md = open(os.path.join(out, "tables.md")).read()
    assert "| N=2, S=14 |" in md and "| Bird Head |" in md and "% " in md


def test_patch_centres_map_back_to_image_pixels():
    """A 40 x 80 image: the square crop has side 80 px, scale 0.7 at SIZE = 56; patch (i, j)'s
    centre 14 j + 7 crop px is x = 20 j + 10, y = 20 i + 10 - 20 (the square starts 20 px above)."""
    feat = make_featurizer("classical", image_size=SIZE)
    image = np.full((40, 80, 3), 200, np.uint8)
    canvas, m = datasets.to_canvas(image, np.ones((40, 80), bool), 2 * SIZE)
    _, tf = feat.describe(canvas[None], m[None])
    c = pin.patch_centres(feat, (np.asarray(tf.offset[0]), float(tf.scale[0])), pin._footprint(m), (40, 80))
    np.testing.assert_allclose(c[0, :, 0], [10, 30, 50, 70], atol=1e-4)
    np.testing.assert_allclose(c[:, 0, 1], [-10, 10, 30, 50], atol=1e-4)


def _hand_features():
    """Three images on a 2 x 2 grid, D = 2, one part. Images 0 and 1 show the part at the
    patch whose descriptor is [1, 0]; image 2's part sits at patch (0, 0) with [0.6, 0.8] while
    its [1, 0] patch (1, 1) lies outside the part, so a trial targeting image 2 always fails and
    any other trial succeeds (the pooled mean always scores [1, 0]-patches highest)."""
    other = np.array([0.0, 1.0])
    spatial = np.tile(other, (3, 2, 2, 1))
    spatial[0, 0, 1] = [1, 0]
    spatial[1, 1, 0] = [1, 0]
    spatial[2, 0, 0] = [0.6, 0.8]
    spatial[2, 1, 1] = [1, 0]
    hit = np.zeros((3, 2, 2), bool)
    hit[0, 0, 1] = hit[1, 1, 0] = hit[2, 0, 0] = True
    stats = stats_lib.accumulate(stats_lib.NegativeStats.empty(2), spatial.reshape(3, 4, 2))
    return pin.PartFeatures(spatial.astype(np.float16), np.zeros((3, 2, 2, 2)), np.ones((3, 2, 2), bool),
                            {7: (np.arange(3), hit, hit)}, stats)


def test_hand_computed_trials():
    feats = _hand_features()
    res = pin.run_trials(feats, 7, 2, 30, np.random.default_rng(1), trial_batch=8)
    assert res.trials == 30
    assert res.successes == int(np.sum(res.targets != 2))
    assert 0 < res.successes < 30
    # Image 2's arg-max is its [1, 0] patch (1, 1), flat index 3, outside its part.
    assert (res.best[res.targets == 2] == 3).all()
    assert pin.run_trials(feats, 7, 3, 5, np.random.default_rng(0)) is None  # needs 4 images
    assert pin.run_trials(feats, 8, 1, 5, np.random.default_rng(0)) is None  # part never seen


def test_outside_patches_are_never_chosen():
    feats = _hand_features()
    inside = feats.inside.copy()
    inside[2, 1, 1] = False  # image 2's [1, 0] patch falls in a black band
    res = pin.run_trials(feats._replace(inside=inside), 7, 2, 20, np.random.default_rng(2), trial_batch=8)
    assert res.successes == 20


def test_bad_input_is_a_user_error(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    assert main(["eval", "partimagenet", "--annotations", str(bad), "--images", str(tmp_path),
                 "--out", str(tmp_path / "o")]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert main(["eval", "partimagenet", "--annotations", str(bad), "--images", str(tmp_path),
                 "--out", str(tmp_path / "o"), "--trials", "0"]) == 2
    assert "trials" in capsys.readouterr().err
