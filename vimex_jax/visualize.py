"""Pictures of what the engine found (paper Figure 1), drawn with OpenCV on (H, W, 3) uint8 RGB.

- :func:`detections_image`: each detection's mask outline and label, and beside the scene a row
  per detection with its nearest exemplars as thumbnails (green border: positive, red: negative)
  — the explanation of the any-top-K decision (section 5.1).
- :func:`part_probability_image` and :func:`part_heatmap`: a part field (section 5.2) read at
  each object pixel's observed 3D point, as a heatmap over the RGB.
- :func:`draw_grasps`: grasps drawn by projecting the gripper's boxes into the image (section 6).

Host-side NumPy and OpenCV only; everything returns a new image and leaves its input alone.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from jaxtyping import Bool, Float, UInt8

from vimex_jax.errors import FileFormatError, InputError

GREEN = (40, 200, 60)
RED = (220, 50, 40)
WHITE = (255, 255, 255)
# Distinct outline colours for detections (RGB).
PALETTE = ((255, 190, 0), (0, 200, 255), (255, 80, 200), (120, 255, 80), (255, 120, 40), (160, 120, 255))


def _rgb(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 3 or img.dtype != np.uint8:
        raise InputError(f"image must be (H, W, 3) uint8 RGB, got {img.dtype}{img.shape}")
    return np.ascontiguousarray(img.copy())


def _text(img, text: str, org: tuple[int, int], scale: float = 0.45, colour=WHITE) -> None:
    """Text with a dark outline so it reads on any background."""
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def write_png(path: str | os.PathLike, image) -> Path:
    """Save an RGB image as PNG atomically (temporary file, then rename)."""
    img = _rgb(image)
    ok, data = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise FileFormatError(f"{path}: could not encode the PNG")
    p = Path(path).expanduser()
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp")
    tmp.write_bytes(data.tobytes())
    os.replace(tmp, p)
    return p


def thumbnail(image, mask=None, size: int = 64) -> UInt8[np.ndarray, "S S 3"]:
    """A ``size`` × ``size`` thumbnail of the object: the tight square around ``mask`` (whole
    image when None), background greyed out."""
    img = _rgb(image)
    if mask is not None:
        m = np.asarray(mask, bool)
        if m.shape != img.shape[:2]:
            raise InputError(f"thumbnail mask is {m.shape}, the image {img.shape[:2]}")
        if m.any():
            img = np.where(m[..., None], img, (img * 0.3 + 90).astype(np.uint8))
            rows, cols = np.nonzero(m)
            cy, cx = (rows.min() + rows.max()) / 2, (cols.min() + cols.max()) / 2
            half = max(rows.max() - rows.min(), cols.max() - cols.min()) / 2 + 2
            y0, y1 = int(max(cy - half, 0)), int(min(cy + half + 1, img.shape[0]))
            x0, x1 = int(max(cx - half, 0)), int(min(cx + half + 1, img.shape[1]))
            img = img[y0:y1, x0:x1]
    h, w = img.shape[:2]
    side = max(h, w)
    canvas = np.full((side, side, 3), 90, np.uint8)
    canvas[(side - h) // 2:(side - h) // 2 + h, (side - w) // 2:(side - w) // 2 + w] = img
    return cv2.resize(canvas, (size, size), interpolation=cv2.INTER_AREA)


def detections_image(
    rgb: UInt8[np.ndarray, "H W 3"],
    masks: Sequence[Bool[np.ndarray, "H W"]],
    labels: Sequence[str],
    neighbours: Sequence[Sequence[tuple]] = (),
    thumb: int = 64,
) -> UInt8[np.ndarray, "H W2 3"]:
    """The scene with every detection outlined and labelled, and a panel on the right with one
    row per detection: its nearest neighbours as thumbnails.

    masks, labels: one per detection. neighbours: per detection, ``(image or None, caption,
    is_positive)`` tuples nearest first (image: a thumbnail-able RGB, e.g. from
    :func:`thumbnail`; None draws a grey tile with the caption only).
    """
    img = _rgb(rgb)
    if len(masks) != len(labels):
        raise InputError(f"got {len(masks)} masks but {len(labels)} labels")
    for i, (m, label) in enumerate(zip(masks, labels)):
        m = np.asarray(m, bool)
        if m.shape != img.shape[:2]:
            raise InputError(f"detection {i} mask is {m.shape}, the image {img.shape[:2]}")
        colour = PALETTE[i % len(PALETTE)]
        tint = img.astype(np.float32)
        tint[m] = 0.75 * tint[m] + 0.25 * np.asarray(colour, np.float32)
        img = tint.astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, colour, 2, cv2.LINE_AA)
        if m.any():
            rows, cols = np.nonzero(m)
            _text(img, f"{i}: {label}", (int(cols.min()), max(int(rows.min()) - 6, 12)), colour=colour)
    if not any(len(n) for n in neighbours):
        return img
    h = img.shape[0]
    cols_n = max(len(n) for n in neighbours)
    row_h = thumb + 18
    panel = np.full((max(h, row_h * len(neighbours) + 6), 8 + cols_n * (thumb + 6), 3), 30, np.uint8)
    for i, row in enumerate(neighbours):
        y = 4 + i * row_h
        _text(panel, f"{i}", (2, y + 12), colour=PALETTE[i % len(PALETTE)])
        for j, (image, caption, positive) in enumerate(row):
            x = 8 + j * (thumb + 6)
            tile = np.full((thumb, thumb, 3), 70, np.uint8) if image is None else cv2.resize(
                _rgb(image), (thumb, thumb), interpolation=cv2.INTER_AREA)
            panel[y + 14:y + 14 + thumb, x:x + thumb] = tile
            cv2.rectangle(panel, (x, y + 14), (x + thumb - 1, y + 13 + thumb), GREEN if positive else RED, 2)
            _text(panel, str(caption)[:10], (x, y + 11), 0.33)
    out = np.full((max(h, panel.shape[0]), img.shape[1] + panel.shape[1], 3), 30, np.uint8)
    out[:h, :img.shape[1]] = img
    out[:panel.shape[0], img.shape[1]:] = panel
    return out


def part_probability_image(
    prob: Float[np.ndarray, "X Y Z"],
    origin: Float[np.ndarray, "3"],
    voxel_size: Float[np.ndarray, "3"],
    depth: Float[np.ndarray, "H W"],
    intrinsics,
    mask: Bool[np.ndarray, "H W"],
) -> Float[np.ndarray, "H W"]:
    """The part field read at each masked pixel's observed 3D point (the voxel containing it),
    (H, W) in [0, 1], NaN outside the mask, without depth, or outside the grid.

    prob: one part's ``ObjectField.part_prob[n]``; origin, voxel_size: its ``grid`` (metres,
    camera frame); intrinsics: anything ``camera.intrinsics_from`` accepts.
    """
    from vimex_jax.geometry import camera

    intr = camera.intrinsics_from(intrinsics)
    prob = np.asarray(prob, np.float32)
    d = np.asarray(depth, np.float32)
    m = np.asarray(mask, bool)
    if d.shape != m.shape or prob.ndim != 3:
        raise InputError(f"depth {d.shape} and mask {m.shape} must agree and prob must be (X, Y, Z), got {prob.shape}")
    out = np.full(d.shape, np.nan, np.float32)
    rows, cols = np.nonzero(m & np.isfinite(d) & (d > 0))
    z = d[rows, cols].astype(np.float64)
    pts = np.stack([(cols - float(intr.cx)) * z / float(intr.fx), (rows - float(intr.cy)) * z / float(intr.fy), z], 1)
    idx = np.floor((pts - np.asarray(origin, np.float64)) / np.asarray(voxel_size, np.float64)).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(prob.shape)), axis=1)
    i = idx[inside]
    out[rows[inside], cols[inside]] = prob[i[:, 0], i[:, 1], i[:, 2]]
    return out


def part_heatmap(
    rgb: UInt8[np.ndarray, "H W 3"], prob_image: Float[np.ndarray, "H W"], alpha: float = 0.6, title: str = ""
) -> UInt8[np.ndarray, "H W 3"]:
    """``prob_image`` (values in [0, 1]; NaN = not drawn) as a JET heatmap blended over the RGB,
    the rest of the image darkened; a colour bar at the bottom left."""
    img = _rgb(rgb)
    p = np.asarray(prob_image, np.float32)
    if p.shape != img.shape[:2]:
        raise InputError(f"prob_image is {p.shape}, the image {img.shape[:2]}")
    ok = np.isfinite(p)
    heat = cv2.cvtColor(cv2.applyColorMap((np.clip(np.nan_to_num(p), 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_JET),
                        cv2.COLOR_BGR2RGB)
    out = (img * 0.45).astype(np.uint8)
    out[ok] = (alpha * heat[ok] + (1 - alpha) * img[ok]).astype(np.uint8)
    bar = cv2.cvtColor(cv2.applyColorMap(np.linspace(0, 255, 100).astype(np.uint8)[None].repeat(8, 0),
                                         cv2.COLORMAP_JET), cv2.COLOR_BGR2RGB)
    h = img.shape[0]
    if h > 30 and img.shape[1] > 120:
        out[h - 16:h - 8, 10:110] = bar
        _text(out, "0", (2, h - 8), 0.35)
        _text(out, "1", (112, h - 8), 0.35)
    if title:
        _text(out, title, (8, 18))
    return out


def gripper_segments(gripper, width: float, pose) -> Float[np.ndarray, "E 2 3"]:
    """The edges of the gripper's three boxes at opening ``width``, (36, 2, 3) camera-frame
    segment end points (metres) for ``pose`` (gripper → camera)."""
    from vimex_jax.grasp.gripper import gripper_mesh

    verts = gripper_mesh(gripper, min(float(width), float(gripper.max_opening)), np.asarray(pose)).vertices
    # Corner i of a box has bits (x, y, z) = (i & 1, i >> 1 & 1, i >> 2 & 1): edges flip one bit.
    edges = [(i, i | b) for i in range(8) for b in (1, 2, 4) if not i & b]
    return np.stack([verts[[8 * box + a, 8 * box + c]] for box in range(3) for a, c in edges])


def draw_grasps(
    rgb: UInt8[np.ndarray, "H W 3"],
    poses: Float[np.ndarray, "G 4 4"],
    widths: Float[np.ndarray, " G"],
    intrinsics,
    gripper=None,
    colours: Sequence[tuple[int, int, int]] | None = None,
    thickness: int = 2,
) -> UInt8[np.ndarray, "H W 3"]:
    """Grasps drawn as the projected edges of the gripper's boxes, the first on top; a dot at
    the grasp centre. colours: RGB per grasp (default green for the first to red for the last).
    Segments with an end behind the camera are skipped."""
    from vimex_jax.geometry import camera
    from vimex_jax.grasp.gripper import GripperConfig
    from vimex_jax.outputs import grasp_colour

    img = _rgb(rgb)
    gripper = gripper or GripperConfig()
    intr = camera.intrinsics_from(intrinsics)
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    widths = np.broadcast_to(np.asarray(widths, np.float64), (len(poses),))
    fx, fy, cx, cy = (float(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy))

    def px(p):
        return int(round(fx * p[0] / p[2] + cx)), int(round(fy * p[1] / p[2] + cy))

    for g in reversed(range(len(poses))):
        colour = colours[g] if colours is not None else tuple(int(255 * c) for c in grasp_colour(g, len(poses)))
        for a, b in gripper_segments(gripper, widths[g], poses[g]):
            if a[2] > 1e-3 and b[2] > 1e-3:
                cv2.line(img, px(a), px(b), colour, thickness, cv2.LINE_AA)
        centre = poses[g][:3, 3]
        if centre[2] > 1e-3:
            cv2.circle(img, px(centre), thickness + 1, colour, -1, cv2.LINE_AA)
    return img


def side_by_side(*images: UInt8[np.ndarray, "H W 3"]) -> UInt8[np.ndarray, "H W2 3"]:
    """Images of equal height placed left to right with a 4-pixel gap."""
    imgs = [_rgb(i) for i in images]
    h = max(i.shape[0] for i in imgs)
    gap = np.full((h, 4, 3), 30, np.uint8)
    padded = [np.pad(i, ((0, h - i.shape[0]), (0, 0), (0, 0)), constant_values=30) for i in imgs]
    return np.concatenate([x for i in padded for x in (i, gap)][:-1], axis=1)
