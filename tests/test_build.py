"""Building negative stores: folders, COCO instances, resumption after failures and kills, CLI."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import cv2
import jax
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from vimex_jax import cli, datasets
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.features import preprocess
from vimex_jax.features.classical import ClassicalFeaturizer
from vimex_jax.recognition import build, stats
from vimex_jax.recognition.store import NegativeStore

SIZE = 28  # crop side: a 2×2 patch grid keeps every build fast
CONFIG = build.BuildConfig(chunk=3, batch=2)
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


FEATURIZER = ClassicalFeaturizer(image_size=SIZE)


def featurizer():
    """One shared instance, so compiled featurization is reused across tests."""
    return FEATURIZER


def blob_image(rng, h, w):
    """Smooth colour blobs (so patch descriptors differ) as uint8 RGB."""
    small = rng.integers(0, 256, (max(2, h // 8), max(2, w // 8), 3), dtype=np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def interior_mask(rng, h, w):
    m = np.zeros((h, w), bool)
    y0, x0 = rng.integers(2, h // 4), rng.integers(2, w // 4)
    m[y0 : h - rng.integers(2, h // 4), x0 : w - rng.integers(2, w // 4)] = True
    return m


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """11 images of two sizes under nested folders, masks beside them, plus the arrays."""
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    images, masks, names = [], [], []
    for i in range(11):
        h, w = (40, 52) if i % 2 else (48, 36)
        img, m = blob_image(rng, h, w), interior_mask(rng, h, w)
        name = f"{'ab'[i % 2]}/img{i:02d}.png"
        for sub, arr in (("images", img[..., ::-1]), ("masks", m.astype(np.uint8) * 255)):
            os.makedirs(root / sub / name[0], exist_ok=True)
            cv2.imwrite(str(root / sub / name), arr)
        images.append(img)
        masks.append(m)
        names.append(name)
    order = np.argsort(names)
    return {
        "images": str(root / "images"),
        "masks": str(root / "masks"),
        "arrays": [images[i] for i in order],
        "mask_arrays": [masks[i] for i in order],
        "names": [names[i] for i in order],
    }


@pytest.fixture(scope="module")
def clean_store(folder, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("clean") / "store")
    items = datasets.ImageFolder(folder["images"], masks=folder["masks"])
    result = build.build_store(items, featurizer(), out, CONFIG, progress=False)
    assert (result.count, result.chunks_written, result.chunks_skipped) == (11, 4, 0)
    return out


def assert_same_store(a: str, b: str):
    sa, sb = NegativeStore.open(a, verify=True), NegativeStore.open(b, verify=True)
    assert len(sa) == len(sb)
    np.testing.assert_array_equal(sa.global_chunk(0, len(sa)), sb.global_chunk(0, len(sb)))
    everything = np.arange(len(sa))
    np.testing.assert_array_equal(sa.spatial(everything), sb.spatial(everything))
    np.testing.assert_array_equal(sa.ids, sb.ids)
    assert sa.sources == sb.sources
    assert sa.stats.count == sb.stats.count
    np.testing.assert_array_equal(sa.stats.sum_mean, sb.stats.sum_mean)
    assert sa.stats.sum_sq == sb.stats.sum_sq


def test_folder_store_equals_direct_featurization(folder, clean_store):
    """Each stored row is Featurizer.describe of the image and its mask (section 4 crop)."""
    f = featurizer()
    s = NegativeStore.open(clean_store)
    assert s.sources == folder["names"] and list(s.ids) == list(range(11))
    for shape in {a.shape for a in folder["arrays"]}:
        rows = [i for i, a in enumerate(folder["arrays"]) if a.shape == shape]
        ref, _ = f.describe(np.stack([folder["arrays"][i] for i in rows]),
                            np.stack([folder["mask_arrays"][i] for i in rows]))
        np.testing.assert_allclose(s.global_chunk(0, 11)[rows], np.asarray(ref.glb), atol=1e-3)
        np.testing.assert_allclose(s.spatial(np.array(rows)), np.asarray(ref.spatial).reshape(len(rows), -1, f.dim),
                                   atol=2e-3)
    # Statistics from the same pass equal the sums over the stored descriptors.
    expect = stats.accumulate(stats.NegativeStats.empty(f.dim), s.spatial(np.arange(11)).astype(np.float32))
    np.testing.assert_allclose(s.stats.sum_mean, expect.sum_mean, atol=1e-2)
    np.testing.assert_allclose(s.c_mean, stats.c_mean(expect), atol=1e-3)


def test_canvas_crop_equals_full_image_crop():
    rng = np.random.default_rng(3)
    img = blob_image(rng, 40, 52)
    m = np.zeros((40, 52), bool)
    m[5:30, 8:40] = True
    crop = jax.jit(preprocess.crop_square, static_argnums=2)
    direct, _ = crop(img, m, SIZE)
    via, _ = crop(*datasets.to_canvas(img, m, 2 * SIZE), SIZE)
    np.testing.assert_allclose(np.asarray(via), np.asarray(direct), atol=1e-5)
    # A box larger than the canvas is shrunk first (area averaging), close to the direct crop.
    big = blob_image(rng, 150, 120)
    mb = np.zeros((150, 120), bool)
    mb[10:140, 12:110] = True
    direct, _ = crop(big, mb, SIZE)
    via, _ = crop(*datasets.to_canvas(big, mb, 2 * SIZE), SIZE)
    assert np.abs(np.asarray(via) - np.asarray(direct)).mean() < 0.02
    empty_img, empty_mask = datasets.to_canvas(img, np.zeros((40, 52), bool), 2 * SIZE)
    assert not empty_mask.any() and not empty_img.any()


def test_injected_failure_then_resume_equals_clean(folder, clean_store, tmp_path):
    out = str(tmp_path / "store")
    items = datasets.ImageFolder(folder["images"], masks=folder["masks"])

    def fail_after_second(k, record):
        if k == 1:
            raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        build.build_store(items, featurizer(), out, CONFIG, progress=False, on_chunk=fail_after_second)
    with pytest.raises(FileFormatError, match="incomplete"):
        NegativeStore.open(out)
    done = []
    result = build.build_store(items, featurizer(), out, CONFIG, progress=False, on_chunk=lambda k, r: done.append(k))
    assert done == [2, 3] and (result.chunks_written, result.chunks_skipped) == (2, 2)
    assert_same_store(out, clean_store)
    # A finished store is left alone by a rerun.
    again = build.build_store(items, featurizer(), out, CONFIG, progress=False)
    assert (again.chunks_written, again.chunks_skipped) == (0, 4)


KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    from vimex_jax import datasets
    from vimex_jax.features.classical import ClassicalFeaturizer
    from vimex_jax.recognition import build
    images, masks, out = sys.argv[1:4]
    items = datasets.ImageFolder(images, masks=masks)
    # Slow chunks so the test can kill the build between them.
    build.build_store(items, ClassicalFeaturizer(image_size=28), out, build.BuildConfig(chunk=3, batch=2),
                      progress=False, on_chunk=lambda k, r: time.sleep(1.0))
    """
)


def test_killed_build_resumes_to_the_same_store(folder, clean_store, tmp_path):
    out = str(tmp_path / "store")
    script = tmp_path / "build.py"
    script.write_text(KILL_SCRIPT)
    env = dict(os.environ, PYTHONPATH=REPO, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen([sys.executable, str(script), folder["images"], folder["masks"], out], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    first = os.path.join(out, "chunks", "000000", "record.json")
    deadline = time.time() + 180
    while not os.path.exists(first) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    log = proc.communicate()[0].decode()
    assert os.path.exists(first), log
    landed = sorted(os.listdir(os.path.join(out, "chunks")))
    assert "000003" not in landed, "the build finished before it was killed"
    with pytest.raises(FileFormatError, match="incomplete"):
        NegativeStore.open(out)
    items = datasets.ImageFolder(folder["images"], masks=folder["masks"])
    result = build.build_store(items, featurizer(), out, CONFIG, progress=False)
    assert result.chunks_skipped >= 1 and result.chunks_written >= 1
    assert_same_store(out, clean_store)
    assert not [n for n in os.listdir(os.path.join(out, "chunks")) if n.startswith(".")]


def test_resume_with_other_settings_is_refused(folder, clean_store):
    items = datasets.ImageFolder(folder["images"], masks=folder["masks"])
    with pytest.raises(MismatchError, match="global_dtype"):
        build.build_store(items, featurizer(), clean_store, build.BuildConfig(chunk=3, batch=2, dtype="float32"),
                          progress=False)
    fewer = datasets.ImageFolder(folder["images"], masks=folder["masks"], limit=5)
    with pytest.raises(MismatchError, match="image list differs"):
        build.build_store(fewer, featurizer(), clean_store, CONFIG, progress=False)
    with pytest.raises(MismatchError, match="featurizer.image_size"):
        build.build_store(items, ClassicalFeaturizer(image_size=42), clean_store, CONFIG, progress=False)


def test_bad_inputs_name_the_file(folder, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        datasets.ImageFolder(tmp_path / "nope")
    (tmp_path / "imgs").mkdir()
    with pytest.raises(InputError, match="no images"):
        datasets.ImageFolder(tmp_path / "imgs")
    (tmp_path / "imgs" / "broken.png").write_bytes(b"not a png")
    items = datasets.ImageFolder(tmp_path / "imgs")
    with pytest.raises(FileFormatError, match="broken.png"):
        build.build_store(items, featurizer(), tmp_path / "out", CONFIG, progress=False)
    (tmp_path / "masks").mkdir()
    cv2.imwrite(str(tmp_path / "imgs" / "broken.png"), np.zeros((20, 20, 3), np.uint8))
    with pytest.raises(InputError, match="no mask for image 'broken.png'"):
        datasets.ImageFolder(tmp_path / "imgs", masks=tmp_path / "masks").load(0)
    cv2.imwrite(str(tmp_path / "masks" / "broken.png"), np.zeros((20, 20), np.uint8))
    with pytest.raises(InputError, match="empty"):
        datasets.ImageFolder(tmp_path / "imgs", masks=tmp_path / "masks").load(0)
    empty = datasets.ArrayImages([np.zeros((20, 20, 3), np.uint8)], [np.zeros((20, 20), bool)], ["mine"])
    with pytest.raises(InputError, match="'mine' has an empty mask"):
        build.build_store(empty, featurizer(), tmp_path / "out2", CONFIG, progress=False)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="not a negative store"):
        build.build_store(datasets.ArrayImages([folder["arrays"][0]]), featurizer(), tmp_path / "taken", CONFIG,
                          progress=False)
    with pytest.raises(InputError, match="--chunk"):
        build.BuildConfig(chunk=0).validate()


def _ellipse(h, w, cy, cx, ry, rx):
    yy, xx = np.mgrid[:h, :w]
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 <= 1.0


def test_coco_instances(tmp_path):
    """Every non-crowd instance mask becomes one crop (section 7), in image then annotation order."""
    rng = np.random.default_rng(7)
    imgs = {1: blob_image(rng, 60, 80), 2: blob_image(rng, 50, 50)}
    (tmp_path / "imgs").mkdir()
    for i, im in imgs.items():
        cv2.imwrite(str(tmp_path / "imgs" / f"{i}.png"), im[..., ::-1])
    ell = _ellipse(60, 80, 30, 40, 15, 25)
    rle = mask_utils.encode(np.asfortranarray(ell.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode()
    anns = [
        {"id": 7, "image_id": 1, "category_id": 1, "iscrowd": 0, "area": 300.0, "bbox": [5, 5, 20, 15],
         "segmentation": [[5, 5, 25, 5, 25, 20, 5, 20]]},
        {"id": 3, "image_id": 1, "category_id": 1, "iscrowd": 0, "area": float(ell.sum()), "bbox": [15, 15, 50, 30],
         "segmentation": rle},
        {"id": 5, "image_id": 2, "category_id": 1, "iscrowd": 0, "area": 200.0, "bbox": [10, 10, 30, 30],
         "segmentation": [[10, 10, 40, 10, 25, 40]]},
        {"id": 9, "image_id": 2, "category_id": 1, "iscrowd": 1, "area": 100.0, "bbox": [0, 0, 10, 10],
         "segmentation": [[0, 0, 10, 0, 10, 10]]},
    ]
    ann_file = tmp_path / "ann.json"
    ann_file.write_text(json.dumps({
        "images": [{"id": 2, "file_name": "2.png", "height": 50, "width": 50},
                   {"id": 1, "file_name": "1.png", "height": 60, "width": 80}],
        "annotations": anns, "categories": [{"id": 1, "name": "thing"}],
    }))
    items = datasets.CocoInstances(ann_file, tmp_path / "imgs")
    assert list(items.ids) == [3, 7, 5]
    assert items.sources == ["1.png#3", "1.png#7", "2.png#5"]
    image, mask = items.load(0)
    np.testing.assert_array_equal(image, imgs[1])
    np.testing.assert_array_equal(mask, ell)
    assert items.load(1)[1][5:20, 5:25].all() and not items.load(1)[1][30:].any()
    out = str(tmp_path / "store")
    build.build_store(items, featurizer(), out, CONFIG, progress=False)
    s = NegativeStore.open(out, verify=True)
    ref, _ = featurizer().describe(imgs[1][None], ell[None])
    np.testing.assert_allclose(s.global_chunk(0, 1), np.asarray(ref.glb), atol=1e-3)
    assert list(s.ids) == [3, 7, 5] and s.sources == items.sources
    assert len(datasets.CocoInstances(ann_file, tmp_path / "imgs", limit=2)) == 2
    (tmp_path / "bad.json").write_text("[1, 2]")
    with pytest.raises(FileFormatError, match="bad.json"):
        datasets.CocoInstances(tmp_path / "bad.json", tmp_path / "imgs")


def test_cli_build_info_verify_add(folder, clean_store, tmp_path, capsys):
    out = str(tmp_path / "store")
    argv = ["negatives", "build", folder["images"], "--masks", folder["masks"], "--out", out,
            "--image-size", str(SIZE), "--chunk", "3", "--batch", "2", "--quiet"]
    assert cli.main(argv) == 0
    assert "11 images, 4 chunks written" in capsys.readouterr().out
    assert_same_store(out, clean_store)
    assert cli.main(["negatives", "info", out]) == 0
    text = capsys.readouterr().out
    assert "images:      11" in text and "classical-v2" in text and "D=108" in text
    assert f"{NegativeStore.open(out).c_mean:.6f}" in text
    assert cli.main(["negatives", "verify", out]) == 0
    assert "all checksums match" in capsys.readouterr().out
    assert cli.main(["negatives", "add", out, folder["images"], "--masks", folder["masks"]]) == 0
    assert "now 22" in capsys.readouterr().out
    s = NegativeStore.open(out, verify=True)
    np.testing.assert_array_equal(s.global_chunk(11, 22), s.global_chunk(0, 11))
    path = os.path.join(out, "chunks", "000002", "spatial.npy")
    with open(path, "r+b") as f:
        f.seek(-1, os.SEEK_END)
        last = f.read(1)
        f.seek(-1, os.SEEK_END)
        f.write(bytes([last[0] ^ 1]))
    assert cli.main(["negatives", "verify", out]) == 2
    assert "chunks/000002/spatial.npy: checksum mismatch" in capsys.readouterr().err
    assert cli.main(["negatives", "build", "--out", str(tmp_path / "x")]) == 2
    assert "give a SOURCE" in capsys.readouterr().err
