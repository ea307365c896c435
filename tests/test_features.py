"""The classical featurizer, the featurizer registry, image file reading and `vimex featurize`."""

from __future__ import annotations

import json
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax import io
from vimex_jax.cli import main
from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.features import ClassicalConfig, ClassicalFeaturizer, make_featurizer
from vimex_jax.features.classical import describe_one, srgb_to_lab

GRAD = slice(0, 32)  # block layout of the default config: gradients | Lab stats | histogram
LAB = slice(32, 38)
HIST = slice(38, 102)


@pytest.fixture(scope="module")
def feat():
    return ClassicalFeaturizer()


def textured_object(rng, h=224, w=224, colour=(200, 40, 40)):
    """A noisy coloured texture over a black background inside a centred disc."""
    yy, xx = np.mgrid[:h, :w]
    mask = (yy - h / 2) ** 2 + (xx - w / 2) ** 2 < (0.4 * min(h, w)) ** 2
    tex = np.clip(np.asarray(colour) + rng.normal(0, 40, (h, w, 3)), 0, 255)
    return (tex * mask[..., None]).astype(np.uint8), mask


# -- colour conversion ---------------------------------------------------------------------------


def lab_reference(rgb):
    """CIE Lab from the textbook formulas in float64 (sRGB D65)."""
    rgb = np.asarray(rgb, np.float64)
    lin = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    m = np.array([[0.412453, 0.357580, 0.180423], [0.212671, 0.715160, 0.072169], [0.019334, 0.119193, 0.950227]])
    xyz = lin @ m.T / np.array([0.950456, 1.0, 1.088754])
    d = 6 / 29
    f = np.where(xyz > d**3, np.cbrt(xyz), xyz / (3 * d * d) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], -1)


def test_lab_matches_formula_opencv_and_known_colours():
    rng = np.random.default_rng(0)
    rgb = rng.random((32, 32, 3)).astype(np.float32)
    rgb[0, :4] = [[0, 0, 0], [1, 1, 1], [1, 0, 0], [0.01, 0.02, 0.03]]  # incl. the linear segment
    lab = np.asarray(srgb_to_lab(rgb))
    np.testing.assert_allclose(lab, lab_reference(rgb), atol=2e-3)
    # OpenCV interpolates its float tables; it agrees to about half a Lab unit.
    np.testing.assert_allclose(lab, cv2.cvtColor(rgb, cv2.COLOR_RGB2Lab), atol=0.7)
    np.testing.assert_allclose(lab[0, 0], [0, 0, 0], atol=1e-3)
    np.testing.assert_allclose(lab[0, 1], [100, 0, 0], atol=1e-2)
    np.testing.assert_allclose(lab[0, 2], [53.24, 80.09, 67.20], atol=0.05)  # sRGB red


# -- descriptor properties -----------------------------------------------------------------------


def test_unit_norm_and_zero_for_empty_background(feat):
    rng = np.random.default_rng(1)
    img, mask = textured_object(rng)
    d = feat(img[None] / 255.0)
    np.testing.assert_allclose(np.linalg.norm(d.glb, axis=-1), 1.0, atol=1e-5)
    norms = np.linalg.norm(d.spatial[0], axis=-1)
    # Patches with object pixels or the object's outline are unit; pure black ones are zero.
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))  # central differences: 4-neighbours
    touched = cv2.dilate(mask.astype(np.uint8), cross).reshape(16, 14, 16, 14).any(axis=(1, 3))
    np.testing.assert_allclose(norms[touched], 1.0, atol=1e-5)
    np.testing.assert_allclose(norms[~touched], 0.0, atol=1e-7)
    assert not np.isnan(np.asarray(d.spatial)).any()


def test_translation_by_a_patch_shifts_the_grid(feat):
    rng = np.random.default_rng(2)
    img = rng.random((224, 224, 3)).astype(np.float32)
    shifted = np.zeros_like(img)
    shifted[28:, 14:] = img[:-28, :-14]  # 2 patches down, 1 right
    a, b = feat(np.stack([img, shifted]))[1][:2]
    # Patch (r, c) of the original is patch (r + 2, c + 1) of the shifted image. Patches whose
    # gradients see the (replicated) image border in either image are left out.
    np.testing.assert_allclose(b[3:-1, 2:-1], a[1:-3, 1:-2], atol=2e-5)


def test_colour_change_moves_colour_blocks_only_where_lightness_is_equal(feat):
    # Two flat patches of equal Lab lightness but different hue: identical gradients, different colour.
    grey = np.full((224, 224, 3), 0.5, np.float32)
    img = grey.copy()
    img[56:168, 56:168] = [0.8, 0.3, 0.3]
    lab = np.asarray(srgb_to_lab(img[60, 60]))
    other = grey.copy()
    # Search a bluish colour of the same lightness so only the colour part may change.
    b = np.linspace(0.0, 1.0, 2001, dtype=np.float32)
    cand = np.stack([np.full_like(b, 0.3), np.full_like(b, 0.3), b], -1)
    blue = cand[np.argmin(np.abs(np.asarray(srgb_to_lab(cand))[:, 0] - lab[0]))]
    other[56:168, 56:168] = blue
    d = feat(np.stack([img, other]))
    s0, s1 = np.asarray(d.spatial[0, 4:12, 4:12]), np.asarray(d.spatial[1, 4:12, 4:12])
    colour = np.r_[LAB, HIST]
    cos_colour = np.sum(s0[..., colour] * s1[..., colour], -1) / (
        np.linalg.norm(s0[..., colour], axis=-1) * np.linalg.norm(s1[..., colour], axis=-1)
    )
    assert cos_colour.max() < 0.6

    def unit(x):
        n = np.linalg.norm(x, axis=-1, keepdims=True)
        return x / np.maximum(n, 1e-12)

    # Same lightness (to 0.01 Lab units), so the same edges: the gradient blocks agree up to the
    # renormalisation of the whole vector.
    np.testing.assert_allclose(unit(s0[..., GRAD]), unit(s1[..., GRAD]), atol=2e-2)


def test_edge_orientation_lands_in_the_right_bin(feat):
    img = np.zeros((224, 224, 3), np.float32) + 0.2
    img[:, 7 + 14 * 5 :] = 0.9  # vertical step inside patch column 5: gradient along +x, θ = 0
    img2 = np.zeros((224, 224, 3), np.float32) + 0.2
    img2[7 + 14 * 5 :, :] = 0.9  # horizontal step: gradient along +y (down), θ = π/2 → bin 2
    d = feat(np.stack([img, img2]))
    h0 = np.asarray(d.spatial[0, 8, 5, GRAD]).reshape(4, 8)
    h1 = np.asarray(d.spatial[1, 5, 8, GRAD]).reshape(4, 8)
    assert h0[:, 0].sum() > 0 and np.allclose(h0[:, 1:], 0, atol=1e-6)
    assert h1[:, 2].sum() > 0 and np.allclose(np.delete(h1, 2, axis=1), 0, atol=1e-6)


def thickness_reference(cfg: ClassicalConfig, crop: np.ndarray) -> np.ndarray:
    """(S, S, K) one-hot thickness classes by scipy's binary opening (outside the crop is 0)."""
    from scipy import ndimage

    fg = crop.max(-1) >= cfg.background_level
    levels = [fg] + [ndimage.binary_opening(fg, np.ones((2 * r + 1, 2 * r + 1), bool), border_value=0) & fg
                     for r in cfg.thickness_radii]
    levels.append(np.zeros_like(fg))
    levels = np.stack(levels, -1).astype(np.float64)
    return levels[..., :-1] - levels[..., 1:]


def reference_patch(cfg: ClassicalConfig, crop: np.ndarray, r: int, c: int) -> np.ndarray:
    """One patch descriptor by explicit loops over its pixels (the definition, in numpy)."""
    p, s, n_c, n_o, nb = cfg.patch_size, cfg.stride, cfg.cells, cfg.orientations, cfg.hist_bins
    lab = lab_reference(crop)
    light = np.pad(lab[..., 0] / 100.0, 1, mode="edge")
    hog = np.zeros((n_c, n_c, n_o))
    lab_sum, lab_sq, hist, count = np.zeros(3), np.zeros(3), np.zeros((nb, nb, nb)), 0.0
    width = p / n_c
    for i in range(p):
        for j in range(p):
            y, x = r * s + i, c * s + j
            gx = 0.5 * (light[y + 1, x + 2] - light[y + 1, x])
            gy = 0.5 * (light[y + 2, x + 1] - light[y, x + 1])
            t = (math.atan2(gy, gx) % (2 * math.pi)) / (2 * math.pi / n_o)
            k0, frac = int(math.floor(t)) % n_o, t - math.floor(t)
            g = math.exp(-0.5 * (((i + 0.5) - p / 2) ** 2 + ((j + 0.5) - p / 2) ** 2) / (0.5 * p) ** 2)
            for ci in range(n_c):
                for cj in range(n_c):
                    def share(u, cell):
                        centre = (cell + 0.5) * width
                        if u < width / 2:
                            return float(cell == 0)
                        if u > p - width / 2:
                            return float(cell == n_c - 1)
                        return max(0.0, 1 - abs(u - centre) / width)

                    wgt = g * share(i + 0.5, ci) * share(j + 0.5, cj) * math.hypot(gx, gy)
                    hog[ci, cj, k0] += wgt * (1 - frac)
                    hog[ci, cj, (k0 + 1) % n_o] += wgt * frac
            px = crop[y, x]
            if px.max() >= cfg.background_level:
                count += 1
                lab_sum += lab[y, x]
                lab_sq += lab[y, x] ** 2
                tt = np.clip(px * nb - 0.5, 0, nb - 1)
                wts = [np.maximum(0, 1 - np.abs(tt[ch] - np.arange(nb))) for ch in range(3)]
                hist += np.einsum("i,j,k->ijk", *wts)
    hog = hog.ravel() / max(np.linalg.norm(hog), 1e-12)
    hog = np.minimum(hog, cfg.clip)
    hog /= max(np.linalg.norm(hog), 1e-12)
    mean = lab_sum / count
    std = np.sqrt(np.maximum(lab_sq / count - mean**2, 0))
    stats = np.r_[mean / 100, std / 50]
    vec = np.r_[cfg.weight_gradient * hog, cfg.weight_lab * stats, cfg.weight_hist * np.sqrt(hist.ravel() / count)]
    if cfg.thickness_radii:
        thick = thickness_reference(cfg, crop)[r * s : r * s + p, c * s : c * s + p].sum((0, 1))
        vec = np.r_[vec, cfg.weight_thickness * np.sqrt(thick / count)]
    return vec / np.linalg.norm(vec)


@pytest.mark.parametrize("stride", [14, 7])
def test_patch_descriptor_equals_loop_reference(stride):
    cfg = ClassicalConfig(stride=stride, image_size=56)
    rng = np.random.default_rng(3)
    crop = rng.random((56, 56, 3)).astype(np.float32)
    crop[:10, :] = 0.0  # some background pixels
    _, spatial = jax.jit(lambda x: describe_one(cfg, x))(crop)
    for r, c in [(0, 0), (1, 2), (2, 1)]:
        np.testing.assert_allclose(np.asarray(spatial[r, c]), reference_patch(cfg, crop, r, c), atol=2e-4)


def test_same_object_other_crop_is_nearer_than_another_object(feat):
    rng = np.random.default_rng(4)

    def scene(draw_colour, stripe, centre, radius, hw=(300, 400)):
        h, w = hw
        yy, xx = np.mgrid[:h, :w]
        mask = (yy - centre[1]) ** 2 + (xx - centre[0]) ** 2 < radius**2
        stripes = ((xx + yy) // stripe) % 2 == 0
        obj = np.where(stripes[..., None], draw_colour, 255 - np.asarray(draw_colour))
        clutter = rng.integers(0, 255, (h, w, 3))
        return np.where(mask[..., None], obj, clutter).astype(np.uint8), mask

    a1 = scene((220, 30, 30), 6, (120, 150), 70)
    a2 = scene((220, 30, 30), 6, (260, 140), 95)  # same object, elsewhere and larger
    b1 = scene((30, 60, 220), 15, (200, 150), 80)
    imgs, masks = zip(a1, a2, b1)
    d, tf = feat.describe(np.stack(imgs), np.stack(masks))
    g = np.asarray(d.glb)
    assert g[0] @ g[1] > g[0] @ g[2] + 0.05
    assert g[1] @ g[0] > g[1] @ g[2] + 0.05
    assert np.asarray(tf.valid).all()


def test_jit_batch_equals_eager_single_examples():
    # Eager (op-by-op, no jit) on single crops against the jit-compiled vmapped batch: checks
    # both jit-vs-eager and vmap-vs-loop.
    feat = ClassicalFeaturizer(image_size=56, stride=7)
    rng = np.random.default_rng(5)
    crops = rng.random((3, 56, 56, 3)).astype(np.float32)
    jitted = feat(crops)
    for i in range(3):
        g, s = describe_one(feat.config, crops[i])
        np.testing.assert_allclose(jitted.spatial[i], s, atol=1e-5)
        np.testing.assert_allclose(jitted.glb[i], g, atol=1e-5)


@pytest.mark.parametrize("stride,image_size", [(14, 224), (7, 224), (7, 98), (5, 60)])
def test_grid_size_formula(stride, image_size):
    f = ClassicalFeaturizer(stride=stride, image_size=image_size)
    g = 1 + (image_size - 14) // stride
    d = f(np.zeros((1, image_size, image_size, 3), np.float32))
    assert f.grid == (g, g) and d.spatial.shape == (1, g, g, f.dim)
    assert f.identity()["grid"] == [g, g] and f.name == "classical-v2"


def test_second_batch_does_not_retrace():
    traces = []

    class Counting(ClassicalFeaturizer):
        def apply(self, params, crops):
            traces.append(crops.shape)
            return super().apply(params, crops)

    f = Counting(image_size=56)
    rng = np.random.default_rng(6)
    f(rng.random((2, 56, 56, 3)))
    f(rng.random((2, 56, 56, 3)))
    f.describe(rng.integers(0, 255, (2, 80, 60, 3), dtype=np.uint8))
    f.describe(rng.integers(0, 255, (2, 80, 60, 3), dtype=np.uint8))
    assert len(traces) == 2  # once for __call__, once for describe; never again


def test_bfloat16_output_is_close_to_float32(feat):
    rng = np.random.default_rng(7)
    crops = rng.random((1, 224, 224, 3)).astype(np.float32)
    lo = ClassicalFeaturizer(dtype="bfloat16")(crops)
    assert lo.glb.dtype == np.dtype("bfloat16")
    np.testing.assert_allclose(np.asarray(lo.spatial, np.float32), feat(crops).spatial, atol=1e-2)


def test_bad_configs_and_inputs_raise_input_error(feat):
    with pytest.raises(InputError, match="stride"):
        ClassicalFeaturizer(stride=20)
    with pytest.raises(InputError, match="smaller than the patch"):
        ClassicalFeaturizer(image_size=10)
    with pytest.raises(InputError, match="dtype"):
        ClassicalFeaturizer(dtype="int8")
    with pytest.raises(InputError, match="crops must have shape"):
        feat(np.zeros((1, 100, 100, 3)))
    with pytest.raises(InputError, match="batch"):
        feat.describe(np.zeros((50, 50, 3), np.uint8))


# -- registry ------------------------------------------------------------------------------------


def test_registry_classical_and_errors(tmp_path, monkeypatch):
    monkeypatch.setenv("VIMEX_CACHE", str(tmp_path))
    f = make_featurizer("classical", stride=7, image_size=112)
    assert isinstance(f, ClassicalFeaturizer) and f.grid == (15, 15)
    with pytest.raises(InputError, match="no weights"):
        make_featurizer("classical", weights="/tmp/x")
    with pytest.raises(InputError, match="unknown featurizer"):
        make_featurizer("resnet50")
    with pytest.raises(FileFormatError, match="vimex weights download dinov2_vits14"):
        make_featurizer("dinov2_vits14")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="converted directory or a"):
        make_featurizer("dinov2_vits14", weights=tmp_path / "notes.txt")


# -- file reading --------------------------------------------------------------------------------


def test_read_rgb_mask_depth_and_errors(tmp_path):
    rng = np.random.default_rng(8)
    rgb = rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    np.testing.assert_array_equal(io.read_rgb(tmp_path / "a.png"), rgb)  # RGB order, not BGR
    grey = rgb[..., 0]
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    np.testing.assert_array_equal(io.read_rgb(tmp_path / "g.png"), np.repeat(grey[..., None], 3, -1))
    mask = rng.random((20, 30)) > 0.5
    cv2.imwrite(str(tmp_path / "m.png"), mask.astype(np.uint8) * 255)
    np.testing.assert_array_equal(io.read_mask(tmp_path / "m.png", shape=(20, 30)), mask)
    with pytest.raises(InputError, match="m.png.*30×20.*image is 31×20"):
        io.read_mask(tmp_path / "m.png", shape=(20, 31))
    depth_mm = rng.integers(0, 3000, (20, 30)).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), depth_mm)
    d = io.read_depth(tmp_path / "d.png")
    np.testing.assert_allclose(d[depth_mm > 0], depth_mm[depth_mm > 0] / 1000.0, rtol=1e-6)
    assert np.isnan(d[depth_mm == 0]).all()
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    with pytest.raises(FileFormatError, match="bad.png.*not a readable image"):
        io.read_rgb(tmp_path / "bad.png")
    with pytest.raises(FileFormatError, match="missing.png: no such file"):
        io.read_rgb(tmp_path / "missing.png")
    with pytest.raises(FileFormatError, match="8-bit"):
        io.read_depth(tmp_path / "g.png")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileFormatError, match="no images"):
        io.list_images(tmp_path / "empty")
    assert [p.name for p in io.list_images(tmp_path)] == ["a.png", "bad.png", "d.png", "g.png", "m.png"]


# -- vimex featurize -----------------------------------------------------------------------------


def test_featurize_command_equals_python_api(tmp_path, capsys):
    from vimex_jax.cli.featurize_cmd import write_synthetic

    img_dir = tmp_path / "imgs"
    paths = write_synthetic(img_dir, 3, size=(90, 120))
    # A second image size in the same folder takes its own compiled batch.
    rng = np.random.default_rng(9)
    odd = rng.integers(0, 255, (70, 50, 3), dtype=np.uint8)
    cv2.imwrite(str(img_dir / "z_odd.png"), odd[..., ::-1])
    cv2.imwrite(str(img_dir / "masks" / "z_odd.png"), np.zeros((70, 50), np.uint8))  # empty mask
    out = tmp_path / "f.npz"
    rc = main(["featurize", str(img_dir), "--masks", str(img_dir / "masks"), "--out", str(out),
               "--stride", "7", "--image-size", "56", "--batch", "2"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "synthetic_000.png: grid 7x7" in printed and "empty mask" in printed
    saved = np.load(out)
    assert list(saved["names"]) == [p.name for p in paths] + ["z_odd.png"]
    ident = json.loads(str(saved["featurizer"]))
    assert ident["name"] == "classical-v2" and ident["stride"] == 7 and ident["grid"] == [7, 7]

    f = make_featurizer("classical", stride=7, image_size=56)
    imgs = np.stack([io.read_rgb(p) for p in paths])
    masks = np.stack([io.read_mask(img_dir / "masks" / p.name) for p in paths])
    d, tf = f.describe(imgs, masks)
    np.testing.assert_allclose(saved["global"][:3], d.glb, atol=1e-6)
    np.testing.assert_allclose(saved["spatial"][:3], d.spatial, atol=1e-6)
    np.testing.assert_allclose(saved["crop_offset"][:3], tf.offset, atol=1e-6)
    d_odd, _ = f.describe(odd[None], np.zeros((1, 70, 50), bool))
    np.testing.assert_allclose(saved["spatial"][3], d_odd.spatial[0], atol=1e-6)
    assert list(saved["valid"]) == [True, True, True, False]


def test_featurize_command_errors_are_one_line(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["featurize", str(tmp_path / "empty"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "no images" in capsys.readouterr().err

    d = tmp_path / "imgs"
    d.mkdir()
    (d / "broken.jpg").write_bytes(b"\xff\xd8\xff garbage")
    assert main(["featurize", str(d), "--out", str(tmp_path / "o.npz")]) == 2
    err = capsys.readouterr().err
    # One error line (after whatever the progress bar drew), no traceback.
    errors = [line for line in err.splitlines() if line.startswith("vimex featurize: error:")]
    assert len(errors) == 1 and "broken.jpg: not a readable image" in errors[0] and "Traceback" not in err

    (d / "broken.jpg").unlink()
    cv2.imwrite(str(d / "a.png"), np.zeros((20, 30, 3), np.uint8))
    (tmp_path / "m").mkdir()
    cv2.imwrite(str(tmp_path / "m" / "a.png"), np.zeros((21, 30), np.uint8))
    assert main(["featurize", str(d), "--masks", str(tmp_path / "m"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "mask is 30×21" in capsys.readouterr().err
    assert main(["featurize", str(d), "--out", str(tmp_path / "o.txt")]) == 2
    assert ".npz" in capsys.readouterr().err
    assert not (tmp_path / "o.npz").exists()


def test_featurize_synthetic_flag(tmp_path):
    out = tmp_path / "demo.npz"
    assert main(["featurize", str(tmp_path / "demo"), "--synthetic", "2", "--out", str(out),
                 "--image-size", "56", "--quiet"]) == 0
    saved = np.load(out)
    assert saved["global"].shape[0] == 2 and saved["valid"].all()
    np.testing.assert_allclose(np.linalg.norm(saved["global"], axis=-1), 1.0, atol=1e-5)


def test_registry_dinov2_paths(tmp_path, monkeypatch):
    """Weights dir → loaded params handed to the DINOv2 featurizer; wrong variant refused."""
    import sys
    import types

    from test_checkpoint import hub_state_dict, save_pth

    from vimex_jax.backbone import checkpoint, dinov2
    from vimex_jax.errors import MismatchError

    made = []

    class FakeDinoV2Featurizer:  # the registry's contract with features/dinov2.py
        def __init__(self, config, params, *, stride, image_size, dtype):
            made.append((config, params, stride, image_size, dtype))

    monkeypatch.setitem(sys.modules, "vimex_jax.features.dinov2", types.SimpleNamespace(DinoV2Featurizer=FakeDinoV2Featurizer))
    # A tiny model stored under an official name: the registry only routes, it does not care.
    cfg = dinov2.DinoV2Config(variant="dinov2_vits14", embed_dim=32, depth=1, num_heads=2, pos_grid=2)
    params = dinov2.init_params(cfg, jax.random.key(0))
    wdir = checkpoint.save_params(tmp_path / "w", cfg, params)
    make_featurizer("dinov2_vits14", weights=wdir, stride=7, image_size=112, dtype="bfloat16")
    got_cfg, got_params, *rest = made[-1]
    assert got_cfg == cfg and rest == [7, 112, "bfloat16"]
    np.testing.assert_array_equal(np.asarray(got_params["cls_token"].value), np.asarray(params["cls_token"].value))
    # Found in the cache when no weights are given.
    monkeypatch.setenv("VIMEX_CACHE", str(tmp_path / "cache"))
    checkpoint.save_params(tmp_path / "cache" / "weights" / "dinov2_vits14", cfg, params)
    make_featurizer("dinov2_vits14")
    assert made[-1][0] == cfg
    with pytest.raises(MismatchError, match="dinov2_vits14, not the requested dinov2_vitb14"):
        make_featurizer("dinov2_vitb14", weights=wdir)
    # A raw hub file is converted on the fly, checked against the requested variant.
    raw = save_pth(hub_state_dict(), tmp_path / "tiny_pretrain.pth")
    with pytest.raises(MismatchError, match="tiny_pretrain.pth"):
        make_featurizer("dinov2_vitb14", weights=raw)


def test_featurize_command_with_dinov2_weights_equals_python_api(tmp_path):
    from vimex_jax.backbone import checkpoint, dinov2
    from vimex_jax.cli.featurize_cmd import write_synthetic
    from vimex_jax.features.dinov2 import DinoV2Featurizer

    cfg = dinov2.DinoV2Config(variant="dinov2_vits14", embed_dim=32, depth=1, num_heads=2, pos_grid=4)
    params = dinov2.init_params(cfg, jax.random.key(2))
    wdir = checkpoint.save_params(tmp_path / "w", cfg, params)
    paths = write_synthetic(tmp_path / "imgs", 2, size=(64, 80))
    out = tmp_path / "d.npz"
    assert main(["featurize", str(tmp_path / "imgs"), "--masks", str(tmp_path / "imgs" / "masks"),
                 "--featurizer", "dinov2_vits14", "--weights", str(wdir), "--image-size", "56", "--quiet",
                 "--out", str(out)]) == 0
    saved = np.load(out)
    ref = DinoV2Featurizer(cfg, params, image_size=56)
    d, _ = ref.describe(np.stack([io.read_rgb(p) for p in paths]),
                        np.stack([io.read_mask(tmp_path / "imgs" / "masks" / p.name) for p in paths]))
    np.testing.assert_allclose(saved["global"], d.glb, atol=1e-5)
    np.testing.assert_allclose(saved["spatial"], d.spatial, atol=1e-5)
    assert json.loads(str(saved["featurizer"]))["name"] == "dinov2_vits14"


def test_thickness_block_separates_a_thin_bar_from_a_thick_block_whatever_their_colour():
    # A 10 px bar and a 60 px block in the same colour, then with the colours swapped: the
    # thickness block tells them apart by shape alone, and does not change with the paint.
    cfg = ClassicalConfig(image_size=112)
    f = ClassicalFeaturizer(cfg)
    crops = np.zeros((2, 112, 112, 3), np.float32)
    crops[0, 10:100, 10:20] = (0.8, 0.1, 0.1)
    crops[0, 20:90, 40:100] = (0.1, 0.1, 0.8)
    crops[1, 10:100, 10:20] = (0.1, 0.1, 0.8)
    crops[1, 20:90, 40:100] = (0.8, 0.1, 0.1)
    spatial = np.asarray(f.apply(None, jnp.asarray(crops)).spatial)
    thick = slice(cfg.dim - len(cfg.thickness_radii) - 1, cfg.dim)
    bar, block = spatial[:, 3, 1, thick], spatial[:, 4, 5, thick]  # patch centres (49, 21) and (63, 77)
    # Compare directions: the whole descriptor's norm also carries the colour blocks.
    bar, block = (v / np.linalg.norm(v, axis=-1, keepdims=True) for v in (bar, block))
    # The 10 px bar survives the radius-3 opening (7 px) only: class 1; the block's centre
    # survives radius 24 (49 px) but not 48: class 4.
    assert np.argmax(bar[0]) == 1 and np.argmax(block[0]) == 4
    np.testing.assert_allclose(bar[0], bar[1], atol=1e-6)
    np.testing.assert_allclose(block[0], block[1], atol=1e-6)
    # Colour-free: the bar's thickness block is closer to the other paint's bar than to the block.
    assert bar[0] @ bar[1] > bar[0] @ block[1] + 0.5


def test_classical_v1_is_the_layout_without_the_thickness_block():
    v1 = make_featurizer("classical-v1", image_size=56)
    v2 = make_featurizer("classical", image_size=56)
    assert v1.name == "classical-v1" and v1.dim == 102 and v2.name == "classical-v2" and v2.dim == 108
    crop = np.random.default_rng(0).random((1, 56, 56, 3)).astype(np.float32)
    d1, d2 = np.asarray(v1(crop).spatial), np.asarray(v2(crop).spatial)
    # The first 102 entries of v2 are v1's before the final normalisation: the same direction.
    head = d2[..., :102] / np.linalg.norm(d2[..., :102], axis=-1, keepdims=True)
    np.testing.assert_allclose(head, d1, atol=1e-5)
    # Identities survive a JSON round trip (stores and tasks compare them after reading).
    assert json.loads(json.dumps(v2.identity())) == v2.identity()
    with pytest.raises(InputError, match="thickness_radii"):
        ClassicalFeaturizer(thickness_radii=(6, 3))
