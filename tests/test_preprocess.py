"""Section 4 preprocessing: tight square box, background removal, antialiased resize, transforms."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.features import preprocess as pp


def test_mask_box_of_a_hand_made_mask():
    mask = np.zeros((40, 80), bool)
    mask[10:20, 30:60] = True  # rows 10..19, cols 30..59: 10 high, 30 wide
    mask[15, 45] = False  # holes do not matter
    x0, y0, side, nonempty = pp.mask_box(jnp.asarray(mask))
    # The square's side is the longer extent (30); it is centred on the box centre (45, 15).
    assert float(side) == 30.0 and bool(nonempty)
    assert float(x0) == 30.0 and float(y0) == 0.0
    # A tall box: centre x = (5 + 8) / 2 = 6.5, side 20 → x0 = -3.5 (the square leaves the image).
    tall = np.zeros((40, 80), bool)
    tall[2:22, 5:8] = True
    x0, y0, side, _ = pp.mask_box(jnp.asarray(tall))
    assert (float(x0), float(y0), float(side)) == (-3.5, 2.0, 20.0)


def test_background_is_removed_and_square_padding_is_black():
    img = np.full((60, 90, 3), 200, np.uint8)
    mask = np.zeros((60, 90), bool)
    mask[20:40, 10:70] = True  # 20 high, 60 wide → the square has 20 black rows above and below
    crop, t = pp.crop_square(jnp.asarray(img), jnp.asarray(mask), 60)
    crop = np.asarray(crop)
    assert float(t.scale) == 1.0
    np.testing.assert_allclose(crop[:19], 0.0)  # above the object: outside the mask
    np.testing.assert_allclose(crop[41:], 0.0)
    np.testing.assert_allclose(crop[22:38, 2:58], 200 / 255, atol=1e-6)  # the object itself


@pytest.mark.parametrize("size", [224, 100])
def test_antialiased_downscale_is_close_to_inter_area(size):
    rng = np.random.default_rng(0)
    smooth = cv2.GaussianBlur(rng.random((448, 448, 3)).astype(np.float32), (0, 0), 3)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    full = jnp.ones((448, 448), bool)
    crop, _ = pp.crop_square(jnp.asarray(smooth), full, size)
    area = cv2.resize(smooth, (size, size), interpolation=cv2.INTER_AREA)
    assert np.abs(np.asarray(crop) - area).mean() < 0.01


def test_antialiasing_removes_noise_like_inter_area():
    # A non-integer factor (4.48): a plain bilinear resize keeps the noise, the area filter and
    # the antialiased triangle filter both average it away. (The triangle kernel is wider than
    # the area box, so on pure noise they agree on average, not pixel for pixel.)
    noise = np.random.default_rng(1).random((448, 448, 3)).astype(np.float32)
    crop, _ = pp.crop_square(jnp.asarray(noise), jnp.ones((448, 448), bool), 100)
    area = cv2.resize(noise, (100, 100), interpolation=cv2.INTER_AREA)
    aliased = np.asarray(jax.image.resize(noise, (100, 100, 3), "linear", antialias=False))
    err = np.abs(np.asarray(crop) - area).mean()
    assert err < 0.03
    assert np.abs(aliased - area).mean() > 3 * err
    assert abs(float(np.asarray(crop).std()) - float(area.std())) < 0.03


def test_crop_transform_maps_a_mask_pixel_to_the_right_crop_pixel():
    img = np.zeros((120, 160, 3), np.uint8)
    mask = np.zeros((120, 160), bool)
    mask[30:100, 40:110] = True  # 70 × 70 box → scale 140 / 70 = 2
    img[mask] = 60
    y, x = 52, 91
    img[y - 1 : y + 2, x - 1 : x + 2] = 255  # a bright 3×3 spot centred on pixel (x, y)
    crop, t = pp.crop_square(jnp.asarray(img), jnp.asarray(mask), 140)
    centre = np.asarray(pp.image_to_crop(t, jnp.asarray([x + 0.5, y + 0.5])))
    np.testing.assert_allclose(centre, [(x + 0.5 - 40) * 2, (y + 0.5 - 30) * 2], atol=1e-5)
    # The spot's brightness-weighted centroid in the crop sits at the mapped point.
    c = np.asarray(crop)[..., 0]
    bright = np.where(c > 0.5, c, 0.0)
    yy, xx = np.mgrid[: c.shape[0], : c.shape[1]] + 0.5
    np.testing.assert_allclose([np.sum(bright * xx) / bright.sum(), np.sum(bright * yy) / bright.sum()], centre, atol=0.1)
    # The crop mask through the same transform covers the whole (square) crop here.
    assert bool(np.asarray(pp.crop_mask(jnp.asarray(mask), t, 140)).all())
    # Patch-grid coordinates: the centre of patch j sits at crop pixel j * stride + 7.
    np.testing.assert_allclose(pp.crop_to_grid(jnp.asarray([3 * 14 + 7.0, 7.0]), 14, 14), [3.0, 0.0])


def test_empty_mask_gives_a_black_invalid_crop():
    img = np.full((30, 40, 3), 255, np.uint8)
    crop, t = pp.crop_square(jnp.asarray(img), jnp.zeros((30, 40), bool), 28)
    assert not bool(t.valid)
    np.testing.assert_array_equal(np.asarray(crop), 0.0)
    assert not bool(np.asarray(pp.crop_mask(jnp.zeros((30, 40), bool), t, 28)).any())


def test_imagenet_normalisation():
    out = np.asarray(pp.normalize_imagenet(jnp.asarray([[0.485, 0.456, 0.406], [1.0, 1.0, 1.0]])))
    np.testing.assert_allclose(out[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(out[1], (1 - np.array(pp.IMAGENET_MEAN)) / np.array(pp.IMAGENET_STD), rtol=1e-6)


def test_input_checks_name_the_problem():
    with pytest.raises(InputError, match="add a batch axis"):
        pp.check_images(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(InputError, match=r"\(B, H, W, 3\)"):
        pp.check_images(np.zeros((1, 10, 10, 4), np.uint8))
    with pytest.raises(InputError, match="dtype int32"):
        pp.check_images(np.zeros((1, 10, 10, 3), np.int32))
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        pp.check_images(np.full((1, 10, 10, 3), 2.0, np.float32))
    with pytest.raises(InputError, match="masks must have shape"):
        pp.check_masks(np.zeros((1, 10, 11), bool), (1, 10, 10, 3))
    assert pp.check_masks(None, (2, 5, 6, 3)).shape == (2, 5, 6)
    assert pp.check_images(np.zeros((1, 4, 4, 3), np.float64)).dtype == np.float32
