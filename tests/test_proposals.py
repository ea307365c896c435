"""Mask proposals: a hand-built table-top scene with a known answer, and SAM's output format."""

import jax
import numpy as np
import pytest

from vimex_jax.errors import InputError
from vimex_jax.proposals import DepthProposer, DepthProposerConfig, connected_components, fit_plane, from_sam

H, W, F = 120, 160, 100.0


def _scene(touching=False):
    """A camera looking down at 45° onto a table 0.8 m away with two boxes (10×10×8 cm)."""
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.stack([(u - W / 2) / F, (v - H / 2) / F, np.ones_like(u)], -1)
    # Table plane: normal n (camera frame), passing through (0, 0, 0.8).
    tilt = np.deg2rad(45)
    n = np.array([0.0, -np.cos(tilt), -np.sin(tilt)])
    p0 = np.array([0.0, 0.0, 0.8])
    t_table = (n @ p0) / (rays @ n)
    depth = t_table.copy()
    labels = np.zeros((H, W), int)
    # Boxes: raise the depth where a box top/sides are (approximate with boxes in image space,
    # then a consistent height above the table).
    boxes = [(30, 50, 60, 75), (30, 50, 95, 110)] if not touching else [(30, 50, 60, 80), (30, 50, 80, 100)]
    for k, (r0, r1, c0, c1) in enumerate(boxes, start=1):
        height = 0.08 if k == 1 else 0.05
        pts = rays[r0:r1, c0:c1] * t_table[r0:r1, c0:c1, None]
        pts = pts + height * n  # lift along the plane normal (towards the camera)
        depth[r0:r1, c0:c1] = pts[..., 2]
        labels[r0:r1, c0:c1] = k
    rgb = np.full((H, W, 3), 120, np.uint8)
    rgb[labels == 1] = (200, 30, 30)
    rgb[labels == 2] = (30, 30, 200)
    points = rays * depth[..., None]
    return rgb, points.astype(np.float32), np.ones((H, W), bool), labels


@pytest.mark.parametrize("touching", [False, True])
def test_depth_proposer_finds_both_boxes(touching):
    rgb, points, valid, labels = _scene(touching)
    proposer = DepthProposer(DepthProposerConfig(max_proposals=4, downsample=2, min_area=50))
    props = proposer(rgb, points, valid, jax.random.key(0))
    masks = np.asarray(props.masks)[np.asarray(props.valid)]
    assert len(masks) == 2
    for k in (1, 2):
        gt = labels == k
        ious = [(m & gt).sum() / (m | gt).sum() for m in masks]
        assert max(ious) > 0.8, (k, ious)


def test_empty_table_gives_no_proposals():
    rgb, points, valid, labels = _scene()
    v, u = np.mgrid[0:H, 0:W] + 0.5
    rays = np.stack([(u - W / 2) / F, (v - H / 2) / F, np.ones_like(u)], -1)
    n = np.array([0.0, -np.cos(np.pi / 4), -np.sin(np.pi / 4)])
    t = (n @ np.array([0, 0, 0.8])) / (rays @ n)
    props = DepthProposer()(rgb, (rays * t[..., None]).astype(np.float32), valid, jax.random.key(1))
    assert not np.asarray(props.valid).any()


def test_connected_components_against_scipy_like_reference():
    rng = np.random.default_rng(0)
    active = rng.random((20, 30)) > 0.45
    right = active & np.roll(active, -1, 1)
    right[:, -1] = False
    down = active & np.roll(active, -1, 0)
    down[-1] = False
    labels = np.asarray(connected_components(right, down, active, 1000))
    # Reference: flood fill.
    ref = -np.ones_like(labels)
    for i, j in zip(*np.nonzero(active)):
        if ref[i, j] >= 0:
            continue
        stack, comp = [(i, j)], []
        ref[i, j] = 0
        while stack:
            a, b = stack.pop()
            comp.append((a, b))
            for da, db in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                c, d = a + da, b + db
                if 0 <= c < 20 and 0 <= d < 30 and active[c, d] and ref[c, d] < 0:
                    ref[c, d] = 0
                    stack.append((c, d))
        lab = min(a * 30 + b for a, b in comp)
        for a, b in comp:
            ref[a, b] = lab
    np.testing.assert_array_equal(labels, ref)


def test_from_sam_format():
    segs = [np.zeros((10, 12), bool) for _ in range(3)]
    segs[0][:2] = True
    segs[1][:5] = True
    anns = [{"segmentation": s, "area": int(s.sum()), "predicted_iou": 0.9} for s in segs]
    props = from_sam(anns, (10, 12), max_proposals=4)
    np.testing.assert_array_equal(np.asarray(props.valid), [True, True, False, False])
    np.testing.assert_array_equal(np.asarray(props.masks[0]), segs[1])
    with pytest.raises(InputError, match="shape"):
        from_sam([{"segmentation": np.zeros((3, 3), bool)}], (10, 12), 2)
    with pytest.raises(InputError, match="RLE"):
        from_sam([{"segmentation": {"counts": "x", "size": [10, 12]}}], (10, 12), 2)


def test_fit_plane_samples_only_valid_points():
    """1 % valid points on z = 0.8 among invalid ones on another plane: a sampler that drew
    invalid points would find no hypothesis with valid inliers (P(valid triple) ~ 1e-6)."""
    rng = np.random.default_rng(0)
    n = 20000
    xy = rng.uniform(-0.5, 0.5, (n, 2))
    valid = np.zeros(n, bool)
    valid[rng.choice(n, 200, replace=False)] = True
    z = np.where(valid, 0.8, 0.3 + 0.5 * xy[:, 0])
    pts = np.concatenate([xy, z[:, None]], 1).astype(np.float32)
    plane = fit_plane(jax.numpy.asarray(pts), jax.numpy.asarray(valid), jax.random.key(0), 32, 0.005)
    np.testing.assert_allclose(np.abs(np.asarray(plane.normal)), [0.0, 0.0, 1.0], atol=1e-4)
    # Oriented towards the camera at the origin: height of the camera = offset = 0.8.
    np.testing.assert_allclose(float(plane.offset), 0.8, atol=1e-4)


@pytest.mark.parametrize("merge_distance, expected", [(0.0, 2), (0.01, 2), (0.06, 1)])
def test_merging_joins_components_only_within_the_merge_distance(merge_distance, expected):
    """The touching boxes (8 and 5 cm tall) step 3 cm in 3D where they meet, so the depth jump
    cuts them apart. Step 5 joins them only when its distance exceeds that step; the apart
    boxes (16 cm) stay two at any of these distances."""
    rgb, points, valid, labels = _scene(touching=True)
    cfg = DepthProposerConfig(max_proposals=4, downsample=2, min_area=50, merge_distance=merge_distance)
    props = DepthProposer(cfg)(rgb, points, valid, jax.random.key(0))
    masks = np.asarray(props.masks)[np.asarray(props.valid)]
    assert len(masks) == expected
    if expected == 1:
        both = labels > 0
        assert (masks[0] & both).sum() / (masks[0] | both).sum() > 0.8
    apart = DepthProposer(cfg)(*_scene(touching=False)[:3], jax.random.key(0))
    assert int(np.asarray(apart.valid).sum()) == 2
