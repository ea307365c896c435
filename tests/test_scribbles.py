"""Scribbles → patches → part descriptors (paper section 4), against hand-computed answers."""

import json

import cv2
import numpy as np
import pytest

from vimex_jax import scribbles
from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.features import preprocess

GEOM = scribbles.PatchGeometry(patch_size=14, stride=14, grid=(16, 16))


def coordinate_grid(h=16, w=16):
    """Spatial descriptors that say where they are: z[r, c] = (r, c, 1)."""
    r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return np.stack([r, c, np.ones_like(r)], axis=-1).astype(np.float32)


def transform_of(mask):
    _, t = preprocess.crop_square(np.zeros(mask.shape + (3,), np.uint8), mask, 224)
    return preprocess.CropTransform(*(np.asarray(x) for x in t))


def test_scribble_on_exact_patches_gives_exactly_their_descriptors():
    # 112x112 image, full mask: the crop is the image at scale 2, so a patch is 7x7 image pixels.
    mask = np.ones((112, 112), bool)
    t = transform_of(mask)
    np.testing.assert_allclose(t.offset, [0.0, 0.0])
    np.testing.assert_allclose(t.scale, 2.0)
    s = np.zeros((112, 112), bool)
    s[14:21, 21:35] = True  # rows of patch row 2, columns of patch cols 3 and 4
    got = scribbles.part_descriptors(coordinate_grid(), s, t, GEOM, mask=mask, min_coverage=0.99)
    np.testing.assert_array_equal(got, [[2, 3, 1], [2, 4, 1]])
    cov = scribbles.patch_coverage(s, t, GEOM)
    expected = np.zeros((16, 16))
    expected[2, 3] = expected[2, 4] = 1.0
    np.testing.assert_allclose(cov, expected, atol=1e-12)


def test_coverage_through_a_non_square_crop_and_threshold():
    # 120 tall x 60 wide: the square crop spans x in [-30, 90), scale 224/120, patches 7.5 px.
    mask = np.ones((120, 60), bool)
    t = transform_of(mask)
    np.testing.assert_allclose(t.offset, [-30.0, 0.0])
    s = np.zeros((120, 60), bool)
    s[30:37, 30:37] = True  # patch (4, 8) spans x, y in [30, 37.5): 49 of its 56.25 px²
    cov = scribbles.patch_coverage(s, t, GEOM)
    expected = np.zeros((16, 16))
    expected[4, 8] = 49 / 56.25
    np.testing.assert_allclose(cov, expected, atol=1e-9)
    got = scribbles.part_descriptors(coordinate_grid(), s, t, GEOM, mask=mask, min_coverage=0.5)
    np.testing.assert_array_equal(got, [[4, 8, 1]])
    with pytest.raises(InputError, match=r"covers no patch .* 90%.*largest coverage 87%"):
        scribbles.part_descriptors(coordinate_grid(), s, t, GEOM, mask=mask, min_coverage=0.9,
                                   image="cup_01.png", part="handle")


def test_scribbled_pixels_outside_the_mask_do_not_count():
    mask = np.zeros((112, 112), bool)
    mask[:, 56:] = True  # right half is the object; crop: side 112, x0 = 28
    t = transform_of(mask)
    s = np.zeros((112, 112), bool)
    s[0:7, 49:63] = True  # half on the background, half on the object
    cov_masked = scribbles.patch_coverage(s & mask, t, GEOM)
    got = scribbles.part_descriptors(coordinate_grid(), s, t, GEOM, mask=mask, min_coverage=0.99)
    # Patch column c covers image x in [28 + 7c, 35 + 7c): c = 4 is [56, 63), the object's part.
    np.testing.assert_array_equal(got, [[0, 4, 1]])
    assert cov_masked[0, 3] == 0.0


def test_scribble_outside_the_mask_is_an_error_naming_image_and_part():
    mask = np.zeros((64, 64), bool)
    mask[20:40, 20:40] = True
    s = np.zeros((64, 64), bool)
    s[0:5, 0:5] = True
    with pytest.raises(InputError, match=r"'handle'.*'cup_01.png'.*outside the object mask"):
        scribbles.part_descriptors(coordinate_grid(), s, transform_of(mask), GEOM, mask=mask,
                                   image="cup_01.png", part="handle")


def test_size_mismatch_errors_name_both_sizes(tmp_path):
    mask = np.ones((64, 48), bool)
    with pytest.raises(InputError, match=r"48x64 .*'rim'.*'mug.png'|'rim'.*'mug.png'.*48x64"):
        scribbles.part_descriptors(coordinate_grid(), np.ones((64, 64), bool), transform_of(mask), GEOM,
                                   mask=mask, image="mug.png", part="rim")
    f = tmp_path / "mug.png"
    cv2.imwrite(str(f), np.full((30, 40), 255, np.uint8))
    with pytest.raises(InputError, match=r"mug.png: scribble is 40x30 .* image is 48x64"):
        scribbles.read_scribble(f, (64, 48))


def test_png_scribble_nonzero_is_scribbled(tmp_path):
    img = np.zeros((10, 12), np.uint8)
    img[2, 3] = 1
    img[5, 7] = 255
    cv2.imwrite(str(tmp_path / "a.png"), img)
    got = scribbles.read_scribble(tmp_path / "a.png", (10, 12))
    assert set(zip(*np.nonzero(got))) == {(2, 3), (5, 7)}


def test_polyline_json_rasterises_to_the_expected_pixels(tmp_path):
    part_dir = tmp_path / "handle"
    part_dir.mkdir()
    f = part_dir / "cup_01.json"
    # A horizontal stroke through pixel centres (10..30, row 20), width 5, plus a tap of width 9.
    f.write_text(json.dumps({"image": "cup_01.png", "part": "handle", "strokes": [
        {"points": [[10.5, 20.5], [30.5, 20.5]], "width": 5},
        {"points": [[40.5, 8.5]], "width": 9},
    ]}))
    got = scribbles.read_scribble(f, (40, 50))
    expected = set()
    # Body: rows 18..22; round caps reach 2 columns beyond the ends for |dy| <= 1, 1 for |dy| = 2.
    for dy, reach in [(-2, 1), (-1, 2), (0, 2), (1, 2), (2, 1)]:
        expected |= {(20 + dy, x) for x in range(10 - reach, 31 + reach)}
    # Disc of radius 4.5 around pixel (8, 40): half-widths 4,4,4,3,2 for |dy| = 0..4.
    for dy, half in [(0, 4), (1, 4), (2, 4), (3, 3), (4, 2)]:
        for sign in {1, -1}:
            expected |= {(8 + sign * dy, x) for x in range(40 - half, 41 + half)}
    assert set(zip(*np.nonzero(got))) == expected


@pytest.mark.parametrize("doc, message", [
    ("{not json", "not a readable scribble JSON"),
    (json.dumps({"image": "other.png", "strokes": []}), "names image 'other.png'"),
    (json.dumps({"part": "lid", "strokes": []}), "names part 'lid'"),
    (json.dumps({"strokes": [{"points": [[1, 2]]}]}), "stroke 0 needs 'points'"),
    (json.dumps({"strokes": [{"points": [[1, 2]], "width": -3}]}), "positive number"),
])
def test_bad_json_is_a_file_format_error_naming_the_file(tmp_path, doc, message):
    (tmp_path / "handle").mkdir()
    f = tmp_path / "handle" / "cup_01.json"
    f.write_text(doc)
    with pytest.raises(FileFormatError, match=message) as err:
        scribbles.read_scribble(f, (20, 20))
    assert "cup_01.json" in str(err.value)


def test_find_scribbles_layout(tmp_path):
    root = tmp_path / "scribbles"
    for part, stem, ext in [("handle", "b", ".png"), ("handle", "a", ".json"), ("body", "a", ".png")]:
        (root / "cup" / part).mkdir(parents=True, exist_ok=True)
        (root / "cup" / part / (stem + ext)).write_bytes(b"")
    found = scribbles.find_scribbles(root, "cup")
    assert list(found) == ["body", "handle"]
    assert list(found["handle"]) == ["a", "b"]
    assert found["handle"]["a"].name == "a.json"
    with pytest.raises(InputError, match=r"no scribbles for object 'mug'.*found folders: cup"):
        scribbles.find_scribbles(root, "mug")
    (root / "cup" / "handle" / "a.png").write_bytes(b"")
    with pytest.raises(InputError, match="two scribble files"):
        scribbles.find_scribbles(root, "cup")


def test_make_part_mean_and_c_A_from_store_statistics():
    from vimex_jax.recognition import stats as nstats

    rng = np.random.default_rng(0)
    neg = rng.normal(size=(5, 4, 3)).astype(np.float32)  # 5 negative images, 4 patches, D = 3
    st = nstats.accumulate(nstats.NegativeStats(0, np.zeros(3), 0.0), neg)
    a = [rng.normal(size=(2, 3)).astype(np.float32), rng.normal(size=(3, 3)).astype(np.float32)]
    part = scribbles.make_part("handle", a, st)
    allA = np.concatenate(a)
    np.testing.assert_allclose(part.mean, allA.mean(0), rtol=1e-6)
    m_bar = neg.astype(np.float64).mean(axis=1).mean(axis=0)
    # c_A is the mean over z in A of z·m̄ (section 4), computed the long way.
    assert part.c_A == pytest.approx(np.mean(allA.astype(np.float64) @ m_bar), rel=1e-5)
    assert scribbles.make_part("handle", a).c_A == 0.0
    with pytest.raises(InputError, match="'handle'.*at least one"):
        scribbles.make_part("handle", np.zeros((0, 3)))
