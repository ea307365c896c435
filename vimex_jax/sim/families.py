"""Parametric object families for the grasp benchmark, built only from convex pieces.

Each :class:`Family` is a row of a small table: its part names, the parts a benchmark asks to
grasp (only parts an 8 cm parallel gripper can pinch somewhere), whether it can lie on its side,
a density (kg/m³) giving plausible masses, ranges for its dimensions (metres), the bounding box
its instances fall in, and a builder that turns drawn dimensions into pieces per part. An
instance is ``(family, seed)``: :func:`make_instance` draws the dimensions and a colour and
texture per part from :data:`PALETTE` (every part its own colour) and is deterministic.

Every part is a union of :class:`~vimex_jax.sim.pieces.Piece` s (boxes, cylinders, capsules),
so a ray-cast and a physics referee see the same exact solid. Hollow bodies (mug, pan, pot) are
a floor disc plus a ring of wall boxes around an open cavity. Closed bodies (kettle, drill,
bottle, tool case) are solid; their density is an effective one (mass over outer volume).

:func:`rest_poses` gives an instance's stable resting rotations: upright (as built) and, for
families that can lie, the convex-hull facets over which the centre of mass stands.

Object frame: metres, z up, resting on z = 0, the main body centred on the z axis.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import numpy as np
from jaxtyping import Float
from scipy.spatial import ConvexHull

from vimex_jax.errors import InputError
from vimex_jax.geometry.starts import support_polygon
from vimex_jax.sim.objects import TEXTURES, PartStyle, SimObject
from vimex_jax.sim.pieces import Piece, align_z, center_of_mass, from_pieces, rotation, translation

#: Wall sectors around a hollow body.
WALL_SECTORS = 16

#: Base colours, pairwise at least 0.3 apart in RGB, so parts of one instance look distinct.
PALETTE: tuple[tuple[float, float, float], ...] = (
    (0.80, 0.12, 0.10),  # red
    (0.15, 0.30, 0.75),  # blue
    (0.95, 0.80, 0.20),  # yellow
    (0.15, 0.55, 0.25),  # green
    (0.10, 0.10, 0.11),  # black
    (0.90, 0.90, 0.88),  # white
    (0.95, 0.50, 0.10),  # orange
    (0.50, 0.20, 0.60),  # purple
    (0.05, 0.60, 0.55),  # teal
    (0.50, 0.30, 0.15),  # brown
    (0.50, 0.50, 0.52),  # grey
    (0.95, 0.40, 0.70),  # pink
    (0.10, 0.15, 0.45),  # navy
    (0.60, 0.85, 0.25),  # lime
    (0.80, 0.60, 0.40),  # wood
)


# -- piece helpers (part index 0; make_instance relabels) -----------------------------------------
#
# Only boxes, cylinders and capsules: ``pieces.piece_points`` does not yet accept hull pieces
# (it unpacks a radius and a half-height before looking at the kind).


def _box(center, half, axis=(0.0, 0.0, 1.0), across=(1.0, 0.0, 0.0)) -> Piece:
    """A box of half-extents ``half`` (local x, y, z): local z along ``axis``, local x as near
    ``across`` as is square to it; the defaults give an axis-aligned box."""
    z = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    x = np.asarray(across, np.float64) - z * (z @ np.asarray(across, np.float64))
    x /= np.linalg.norm(x)
    pose = translation(*center)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    return Piece("box", tuple(float(h) for h in half), pose, 0)


def _capsule(a, b, radius: float) -> Piece:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return Piece("capsule", (radius, np.linalg.norm(b - a) / 2), align_z(b - a, (a + b) / 2), 0)


def _cylinder(a, b, radius: float) -> Piece:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return Piece("cylinder", (radius, np.linalg.norm(b - a) / 2), align_z(b - a, (a + b) / 2), 0)


def _column(*steps) -> list[Piece]:
    """Stacked vertical cylinders, one per (radius, height) step, each on the one below."""
    pieces, z = [], 0.0
    for radius, height in steps:
        pieces.append(_cylinder((0, 0, z), (0, 0, z + height), radius))
        z += height
    return pieces


def _hollow(r_bottom: float, r_top: float, height: float, wall: float, floor: float, n: int = WALL_SECTORS):
    """An open vessel of outer radius r_bottom → r_top: a floor disc and a ring of ``n`` wall boxes.

    Box k is centred at the angle k · 2π / n (so a flat wall faces +x) and leans out with the
    flare. Its width closes the ring at the rim; lower down, where the ring is narrower,
    neighbouring boxes overlap and their outer corners stand out by at most
    (r_top - r_bottom) · tan(π / n).
    """
    lean = np.arctan2(r_top - r_bottom, height)
    slant = height / np.cos(lean)
    half_width = _face(r_top) * np.tan(np.pi / n)
    pieces = []
    for k in range(n):
        a = 2 * np.pi * k / n
        radial = np.array([np.cos(a), np.sin(a), 0.0])
        center = (_face(0.5 * (r_bottom + r_top)) - wall / 2) * radial + [0.0, 0.0, height / 2]
        axis = np.cos(lean) * np.array([0.0, 0.0, 1.0]) + np.sin(lean) * radial
        pieces.append(_box(center, (wall / 2, half_width, slant / 2), axis, across=radial))
    floor_radius = _face(r_bottom) - wall / 2
    pieces.append(_cylinder((0, 0, 0), (0, 0, floor), floor_radius))
    return pieces


def _face(radius: float) -> float:
    """Distance from the axis to a flat wall face of a ring of outer radius ``radius``."""
    return radius * np.cos(np.pi / WALL_SECTORS)


# -- builders: drawn dimensions → {part name: pieces} ------------------------------------------------


def _mug(d):
    r, h, wall, hr = d["radius"], d["height"], d["wall"], d["handle_radius"]
    top = r + d["flare"]
    z_hi, z_lo = 0.82 * h, 0.82 * h - d["span"]
    # The handle's ends sink half a wall into the wall, never into the cavity.
    x_hi, x_lo = (_face(r + (top - r) * z / h) - wall / 2 + hr for z in (z_hi, z_lo))
    x_out = _face(top) + d["reach"]
    handle = [
        _capsule((x_hi, 0, z_hi), (x_out, 0, z_hi), hr),
        _capsule((x_out, 0, z_hi), (x_out + 0.004, 0, z_lo), hr),
        _capsule((x_out + 0.004, 0, z_lo), (x_lo, 0, z_lo), hr),
    ]
    return {"body": _hollow(r, top, h, wall, d["floor"]), "handle": handle}


def _pan(d):
    r, h, wall, tilt, length = d["radius"], d["height"], d["wall"], d["tilt"], d["handle_length"]
    top = r + d["flare"]
    start = np.array([_face(top) - wall - 0.01, 0.0, h - d["handle_thickness"] / 2 - 0.004])
    direction = np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    handle = _box(
        start + direction * length / 2,
        (d["handle_thickness"] / 2, d["handle_width"] / 2, length / 2),
        direction,
        across=(0.0, 0.0, 1.0),
    )
    return {"body": _hollow(r, top, h, wall, d["floor"], n=24), "handle": [handle]}


def _pot(d):
    r, h, wall, hr = d["radius"], d["height"], d["wall"], d["handle_radius"]
    lid_top = h + 0.004
    lid = _cylinder((0, 0, h), (0, 0, lid_top), r + 0.004)
    z, reach, half = h - 0.02, d["handle_reach"], d["handle_width"] / 2
    handles = []
    for s in (1.0, -1.0):
        x0, x1 = s * (_face(r) - wall / 2 + hr), s * (_face(r) + reach)
        handles += [
            _capsule((x0, -half, z), (x1, -half, z), hr),
            _capsule((x1, -half, z), (x1, half, z), hr),
            _capsule((x1, half, z), (x0, half, z), hr),
        ]
    stem = lid_top + 0.012
    knob = [
        _cylinder((0, 0, lid_top), (0, 0, stem), 0.007),
        _cylinder((0, 0, stem), (0, 0, stem + d["knob_height"]), d["knob_radius"]),
    ]
    return {"body": _hollow(r, r, h, wall, d["floor"]) + [lid], "handle": handles, "knob": knob}


def _kettle(d):
    rb, rm, rt, h = d["radius_bottom"], d["radius_mid"], d["radius_top"], d["height"]
    shoulder = 0.5 * (rm + rt)
    body = _column((rb, 0.08 * h), (rm, 0.6 * h), (shoulder, 0.17 * h), (rt, 0.15 * h), (0.012, 0.015))
    hr, z_hi, z_lo = d["handle_radius"], 0.8 * h, 0.35 * h
    x_out = -(rm + d["reach"])
    handle = [
        _capsule((-(shoulder - 0.01), 0, z_hi), (x_out, 0, z_hi), hr),
        _capsule((x_out, 0, z_hi), (x_out, 0, z_lo), hr),
        _capsule((x_out, 0, z_lo), (-(rm - 0.01), 0, z_lo), hr),
    ]
    angle, sr = d["spout_angle"], d["spout_radius"]
    base = np.array([rm - sr - 0.004, 0.0, 0.4 * h])
    tip = base + d["spout_length"] * np.array([np.cos(angle), 0.0, np.sin(angle)])
    return {"body": body, "handle": handle, "spout": [_capsule(base, tip, sr)]}


def _hammer(d):
    # Stands on the side of its head, the handle up; lying is its other rest.
    hl, hw, length = d["head_length"], d["head_width"], d["handle_length"]
    head = [
        _box((0, 0, hw / 2), (hl / 2, hw / 2, hw / 2)),
        _cylinder((hl / 2 - 0.002, 0, hw / 2), (hl / 2 + 0.012, 0, hw / 2), 0.45 * hw),
    ]
    handle = _box((0, 0, hw + length / 2 - 0.005), (d["handle_width"] / 2, d["handle_thickness"] / 2, length / 2))
    return {"head": head, "handle": [handle]}


def _spatula(d):
    # Lies flat: blade, neck and handle share the bottom plane z = 0.
    bl, bw, bt = d["blade_length"], d["blade_width"], d["blade_thickness"]
    hl, hw, ht = d["handle_length"], d["handle_width"], d["handle_thickness"]
    neck = 0.03
    blade = _box((bl / 2, 0, bt / 2), (bl / 2, bw / 2, bt / 2))
    handle = [
        _box((-neck / 2 + 0.002, 0, bt), (neck / 2 + 0.002, 0.006, bt)),
        _box((-neck - hl / 2, 0, ht / 2), (hl / 2, hw / 2, ht / 2)),
    ]
    return {"blade": [blade], "handle": handle}


def _drill(d):
    bx, by, bz = d["battery_length"], d["battery_width"], d["battery_height"]
    base = _box((0, 0, bz / 2), (bx / 2, by / 2, bz / 2))
    tilt, gl = d["grip_tilt"], d["grip_length"]
    direction = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    g0 = np.array([0.0, 0.0, bz - 0.004])
    g1 = g0 + gl * direction
    grip = _box((g0 + g1) / 2, (d["grip_depth"] / 2, d["grip_width"] / 2, gl / 2), direction)
    br, blen = d["barrel_radius"], d["barrel_length"]
    z = g1[2] + 0.7 * br
    back = g1[0] - 0.45 * blen
    barrel = _cylinder((back, 0, z), (back + blen, 0, z), br)
    chuck = _cylinder((back + blen, 0, z), (back + blen + d["chuck_length"], 0, z), d["chuck_radius"])
    return {"top": [barrel, chuck], "handle": [grip], "base": [base]}


def _bottle(d):
    rb, hb, rn, sh = d["radius"], d["body_height"], d["neck_radius"], d["shoulder"]
    body = _column((rb, hb), (0.5 * (rb + rn) + 0.004, sh / 2), (rn + 0.004, sh / 2))
    neck_bottom = hb + sh
    neck_top = neck_bottom + d["neck_length"]
    neck = _cylinder((0, 0, neck_bottom), (0, 0, neck_top), rn)
    cap = _cylinder((0, 0, neck_top), (0, 0, neck_top + d["cap_height"]), rn + d["cap_lip"])
    return {"body": body, "neck": [neck], "cap": [cap]}


def _brush(d):
    # A scrubbing brush resting on its bristles, an angled stick handle at the back.
    hx, hy, hz, bh = d["head_length"], d["head_width"], d["head_height"], d["bristle_height"]
    head = [
        _box((0, 0, bh + hz / 2), (hx / 2, hy / 2, hz / 2)),
        _box((0, 0, bh / 2), (hx / 2 - 0.006, hy / 2 - 0.006, bh / 2)),
    ]
    angle, hr = d["handle_angle"], d["handle_radius"]
    a = np.array([-hx / 2 + 0.02, 0.0, bh + hz - 0.004])
    b = a + d["handle_length"] * np.array([-np.cos(angle), 0.0, np.sin(angle)])
    return {"head": head, "handle": [_capsule(a, b, hr)]}


def _tool_case(d):
    lx, ly, lz = d["length"], d["width"], d["height"]
    body = [
        _box((0, 0, 0.006), (lx / 2 + 0.006, ly / 2 + 0.006, 0.006)),
        _box((0, 0, 0.012 + (lz - 0.012) / 2), (lx / 2, ly / 2, (lz - 0.012) / 2)),
    ]
    half, post, hr = d["handle_length"] / 2, d["post_height"], d["handle_radius"]
    bar_z = lz + post
    posts = [_box((s * half, 0, lz + post / 2), (0.008, 0.011, post / 2)) for s in (-1.0, 1.0)]
    return {"body": body, "handle": posts + [_capsule((-half, 0, bar_z), (half, 0, bar_z), hr)]}


# -- the family table -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Family:
    """One parametric object family.

    name:        the family (and every instance's category).
    parts:       part names, in part-index order.
    asked_parts: the parts a benchmark asks to grasp; each pinchable by an 8 cm gripper.
    can_lie:     whether lying rest poses are used besides upright.
    density:     kg/m³ of every piece.
    dims:        (name, low, high) ranges in metres (angles in radians) drawn per instance.
    extent:      ((low, high) per axis x, y, z): the bounding box every instance falls in, m.
    build:       drawn dims → {part name: [pieces]}.
    """

    name: str
    parts: tuple[str, ...]
    asked_parts: tuple[str, ...]
    can_lie: bool
    density: float
    dims: tuple[tuple[str, float, float], ...]
    extent: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    build: Callable[[dict[str, float]], dict[str, list[Piece]]]


_TABLE = (
    Family("mug", ("body", "handle"), ("body", "handle"), False, 2000.0,
           (("radius", 0.037, 0.044), ("flare", 0.0, 0.004), ("height", 0.085, 0.11), ("wall", 0.004, 0.006),
            ("floor", 0.006, 0.009), ("reach", 0.022, 0.03), ("span", 0.045, 0.06), ("handle_radius", 0.0045, 0.006)),
           ((0.10, 0.14), (0.07, 0.10), (0.08, 0.12)), _mug),
    Family("pan", ("body", "handle"), ("body", "handle"), False, 2700.0,
           (("radius", 0.08, 0.105), ("flare", 0.012, 0.025), ("height", 0.035, 0.055), ("wall", 0.003, 0.004),
            ("floor", 0.004, 0.006), ("handle_length", 0.16, 0.21), ("handle_width", 0.022, 0.028),
            ("handle_thickness", 0.012, 0.016), ("tilt", 0.05, 0.2)),
           ((0.33, 0.45), (0.18, 0.27), (0.035, 0.10)), _pan),
    Family("pot", ("body", "handle", "knob"), ("handle", "knob"), False, 3000.0,
           (("radius", 0.08, 0.105), ("height", 0.09, 0.14), ("wall", 0.0025, 0.0035), ("floor", 0.004, 0.006),
            ("handle_radius", 0.005, 0.007), ("handle_reach", 0.025, 0.035), ("handle_width", 0.05, 0.07),
            ("knob_radius", 0.012, 0.018), ("knob_height", 0.012, 0.02)),
           ((0.20, 0.30), (0.16, 0.22), (0.12, 0.19)), _pot),
    Family("kettle", ("body", "handle", "spout"), ("handle", "spout"), False, 220.0,
           (("radius_bottom", 0.07, 0.085), ("radius_mid", 0.085, 0.1), ("radius_top", 0.05, 0.065),
            ("height", 0.16, 0.21), ("handle_radius", 0.008, 0.011), ("reach", 0.025, 0.035),
            ("spout_angle", 0.6, 0.9), ("spout_length", 0.06, 0.085), ("spout_radius", 0.014, 0.018)),
           ((0.22, 0.32), (0.17, 0.21), (0.17, 0.23)), _kettle),
    Family("hammer", ("head", "handle"), ("head", "handle"), True, 2100.0,
           (("head_length", 0.09, 0.12), ("head_width", 0.022, 0.03), ("handle_length", 0.24, 0.3),
            ("handle_width", 0.028, 0.034), ("handle_thickness", 0.02, 0.025)),
           ((0.10, 0.14), (0.02, 0.035), (0.26, 0.34)), _hammer),
    Family("spatula", ("blade", "handle"), ("blade", "handle"), True, 1200.0,
           (("blade_length", 0.07, 0.1), ("blade_width", 0.055, 0.08), ("blade_thickness", 0.002, 0.003),
            ("handle_length", 0.15, 0.2), ("handle_width", 0.022, 0.028), ("handle_thickness", 0.012, 0.016)),
           ((0.25, 0.34), (0.055, 0.08), (0.011, 0.017)), _spatula),
    Family("drill", ("top", "handle", "base"), ("top", "handle"), True, 1700.0,
           (("battery_length", 0.075, 0.09), ("battery_width", 0.06, 0.075), ("battery_height", 0.03, 0.045),
            ("grip_tilt", 0.12, 0.25), ("grip_length", 0.09, 0.12), ("grip_depth", 0.036, 0.044),
            ("grip_width", 0.028, 0.034), ("barrel_radius", 0.025, 0.031), ("barrel_length", 0.13, 0.17),
            ("chuck_radius", 0.012, 0.016), ("chuck_length", 0.035, 0.05)),
           ((0.17, 0.24), (0.06, 0.075), (0.17, 0.24)), _drill),
    Family("bottle", ("body", "neck", "cap"), ("body", "cap"), True, 900.0,
           (("radius", 0.028, 0.036), ("body_height", 0.12, 0.17), ("shoulder", 0.03, 0.05),
            ("neck_radius", 0.012, 0.015), ("neck_length", 0.015, 0.03), ("cap_height", 0.012, 0.02),
            ("cap_lip", 0.0015, 0.003)),
           ((0.055, 0.073), (0.055, 0.073), (0.18, 0.27)), _bottle),
    Family("scrubbing_brush", ("head", "handle"), ("head", "handle"), True, 650.0,
           (("head_length", 0.11, 0.14), ("head_width", 0.05, 0.065), ("head_height", 0.02, 0.03),
            ("bristle_height", 0.015, 0.025), ("handle_angle", 0.4, 0.7), ("handle_length", 0.1, 0.15),
            ("handle_radius", 0.01, 0.013)),
           ((0.18, 0.28), (0.045, 0.07), (0.08, 0.16)), _brush),
    Family("tool_case", ("body", "handle"), ("handle",), False, 140.0,
           (("length", 0.34, 0.46), ("width", 0.18, 0.26), ("height", 0.11, 0.17), ("handle_length", 0.11, 0.15),
            ("post_height", 0.035, 0.045), ("handle_radius", 0.011, 0.014)),
           ((0.35, 0.48), (0.19, 0.28), (0.15, 0.23)), _tool_case),
)

#: family name → :class:`Family`, in benchmark order (the first eight are the train families).
FAMILIES: dict[str, Family] = {f.name: f for f in _TABLE}
TRAIN_FAMILIES: tuple[str, ...] = tuple(f.name for f in _TABLE[:8])
HELDOUT_FAMILIES: tuple[str, ...] = tuple(f.name for f in _TABLE[8:])


def family(name: str) -> Family:
    """The :class:`Family` called ``name``; InputError naming it when there is none."""
    if name not in FAMILIES:
        raise InputError(f"unknown object family {name!r}; known: {tuple(FAMILIES)}")
    return FAMILIES[name]


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"instance seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def draw_dims(name: str, seed: int) -> dict[str, float]:
    """The dimensions of instance ``(name, seed)``, each uniform in its family's range."""
    fam, seed = family(name), _check_seed(seed)
    rng = np.random.default_rng([seed, tuple(FAMILIES).index(name)])
    return {key: float(rng.uniform(lo, hi)) for key, lo, hi in fam.dims}


def _styles(n: int, rng: np.random.Generator) -> tuple[PartStyle, ...]:
    styles = []
    for k in rng.choice(len(PALETTE), n, replace=False):
        color = np.asarray(PALETTE[k])
        # The pattern's second colour goes towards white on dark parts and black on light ones.
        towards = np.ones(3) if color.mean() < 0.5 else np.zeros(3)
        color2 = color + rng.uniform(0.35, 0.6) * (towards - color)
        styles.append(PartStyle(
            tuple(float(c) for c in color), tuple(float(c) for c in color2),
            str(rng.choice(TEXTURES)), float(rng.uniform(40.0, 160.0)), float(rng.uniform(0.3, 0.6)),
        ))
    return tuple(styles)


def make_instance(name: str, seed: int) -> SimObject:
    """Instance ``seed`` of family ``name``, deterministic and cached (treat as read-only).

    Raises InputError for an unknown family or a seed that is not an integer >= 0.
    """
    family(name)
    return _build(name, _check_seed(seed))


@functools.lru_cache(maxsize=1024)
def _build(name: str, seed: int) -> SimObject:
    fam = FAMILIES[name]
    by_part = fam.build(draw_dims(name, seed))
    if tuple(by_part) != fam.parts:
        raise AssertionError(f"builder of {name!r} made parts {tuple(by_part)}, the family declares {fam.parts}")
    pieces = [dataclasses.replace(p, part=i) for i, part in enumerate(fam.parts) for p in by_part[part]]
    styles = _styles(len(fam.parts), np.random.default_rng([seed, tuple(FAMILIES).index(name), 1]))
    return from_pieces(name, f"{name}_{seed}", fam.parts, styles, pieces, fam.density)


def make_distractor(seed: int) -> SimObject:
    """A plain block, can or bar (one part, "body") that no benchmark case asks about."""
    seed = _check_seed(seed)
    rng = np.random.default_rng([seed, 4242])
    kind = ("block", "can", "bar")[int(rng.integers(3))]
    a, b, c = rng.uniform(0.03, 0.05), rng.uniform(0.02, 0.04), rng.uniform(0.03, 0.07)
    if kind == "block":
        piece = _box((0, 0, c), (a, b, c))
    elif kind == "can":
        piece = _cylinder((0, 0, 0), (0, 0, 2 * c), b + 0.01)
    else:
        piece = _box((0, 0, 0.015), (2 * a, 0.02, 0.015))
    return from_pieces("distractor", f"{kind}_{seed}", ("body",), _styles(1, rng), [piece], 500.0)


# -- rest poses -----------------------------------------------------------------------------------


class RestPose(NamedTuple):
    """A stable resting placement of an object on the plane z = 0.

    kind:         ``"upright"`` (as built) or ``"lying"`` (on a facet of the convex hull).
    transform:    (4, 4) object frame → resting frame; the support lies on z = 0.
    support_area: m² of the support polygon.
    margin:       m from the centre of mass's vertical projection to the support polygon's border.
    """

    kind: str
    transform: Float[np.ndarray, "4 4"]
    support_area: float
    margin: float


def _turn_onto(normal: np.ndarray) -> np.ndarray:
    """A rotation taking the unit vector ``normal`` to -z."""
    down = np.array([0.0, 0.0, -1.0])
    axis = np.cross(normal, down)
    if np.linalg.norm(axis) < 1e-9:
        return np.eye(4) if normal @ down > 0 else rotation((1, 0, 0), np.pi)
    return rotation(axis, float(np.arccos(np.clip(normal @ down, -1, 1))))


def rest_poses(
    obj: SimObject,
    *,
    lying: bool = True,
    min_margin: float = 0.002,
    max_lying: int = 3,
    min_angle_deg: float = 20.0,
) -> tuple[RestPose, ...]:
    """Stable rests of an object made of pieces: upright first, then lying ones by support area.

    A hull facet is a rest when the centre of mass (:func:`pieces.center_of_mass`) projects
    inside it at least ``min_margin`` metres from its border. Lying rests are the largest such
    facets whose normals differ by at least ``min_angle_deg`` from the upright support's and from
    each other's (a bottle's many side strips give a few rolled copies, not 24). Upright is
    returned only when it is stable; InputError when the object has no stable rest at all.
    """
    com = center_of_mass(obj)
    v = obj.vertices
    poses = []
    area, margin = support_polygon(v[v[:, 2] < 1e-6, :2], com[:2])
    if margin >= min_margin:
        poses.append(RestPose("upright", np.eye(4), area, margin))
    if lying:
        hull = ConvexHull(v)
        facets = []  # (area, margin, normal, offset), one per plane of coplanar hull triangles
        for eq in np.unique(np.round(hull.equations, 7), axis=0):
            normal, offset = eq[:3] / np.linalg.norm(eq[:3]), eq[3]
            if any(normal @ f[2] > 1 - 1e-9 for f in facets) or normal[2] < -np.cos(np.deg2rad(min_angle_deg)):
                continue
            on = np.abs(v @ normal + offset) < 1e-6
            basis = align_z(normal, (0, 0, 0))[:3, :2]
            area, margin = support_polygon(v[on] @ basis, com @ basis)
            if margin >= min_margin:
                facets.append((area, margin, normal, offset))
        chosen = []
        for area, margin, normal, _ in sorted(facets, key=lambda f: -f[0]):
            if len(chosen) == max_lying:
                break
            if all(np.degrees(np.arccos(np.clip(normal @ n, -1, 1))) >= min_angle_deg for n in chosen):
                chosen.append(normal)
                turn = _turn_onto(normal)
                p = v @ turn[:3, :3].T
                center = 0.5 * (p.min(0) + p.max(0))
                transform = translation(-center[0], -center[1], -p[:, 2].min()) @ turn
                poses.append(RestPose("lying", transform, area, margin))
    if not poses:
        raise InputError(f"object {obj.name!r} has no stable rest with a {min_margin} m margin")
    return tuple(poses)
