"""Object families, rest poses, splits, benchmark cases and depth noise (vimex_jax.sim)."""

import numpy as np
import pytest
from scipy.spatial import ConvexHull, Delaunay

from vimex_jax.errors import InputError
from vimex_jax.geometry.se3 import transform_points
from vimex_jax.sim import families as F
from vimex_jax.sim import pieces as P
from vimex_jax.sim import protocol as PR
from vimex_jax.sim import render as R
from vimex_jax.sim import scenes as S

TINY = R.default_intrinsics(160, 120, 150.0)  # the 640×480 field of view, 16× cheaper
SEEDS = (0, 1, 7, 1000, 1234)

#: Masses (kg) such objects have in a kitchen or a workshop.
PLAUSIBLE_KG = {
    "mug": (0.2, 0.5),
    "pan": (0.5, 1.5),
    "pot": (0.8, 2.5),
    "kettle": (0.5, 1.5),
    "hammer": (0.3, 0.9),
    "spatula": (0.04, 0.2),
    "drill": (0.8, 2.0),
    "bottle": (0.25, 0.8),
    "scrubbing_brush": (0.1, 0.4),
    "tool_case": (0.8, 3.0),
}


def _closed(mesh) -> bool:
    """A consistently oriented closed surface uses every directed edge once and its reverse once."""
    t = mesh.triangles
    edges = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    as_set = set(map(tuple, edges))
    return len(as_set) == len(edges) and all((b, a) in as_set for a, b in as_set)


def _sorted_rows(a):
    return a[np.lexsort(a.T[::-1])]


# -- families -------------------------------------------------------------------------------------


def test_the_family_table():
    assert tuple(F.FAMILIES) == (
        "mug", "pan", "pot", "kettle", "hammer", "spatula", "drill", "bottle", "scrubbing_brush", "tool_case",
    )
    assert F.TRAIN_FAMILIES == tuple(F.FAMILIES)[:8]
    assert F.HELDOUT_FAMILIES == ("scrubbing_brush", "tool_case")
    lying = {n for n, f in F.FAMILIES.items() if f.can_lie}
    assert lying == {"hammer", "spatula", "drill", "bottle", "scrubbing_brush"}
    assert F.FAMILIES["tool_case"].asked_parts == ("handle",)
    for fam in F.FAMILIES.values():
        assert set(fam.asked_parts) <= set(fam.parts) and fam.asked_parts
    palette = np.asarray(F.PALETTE)
    gaps = np.linalg.norm(palette[:, None] - palette[None], axis=-1) + 9 * np.eye(len(palette))
    assert gaps.min() >= 0.3


@pytest.mark.parametrize("name", list(F.FAMILIES))
def test_instances_are_convex_closed_pieces_matching_the_components(name):
    fam = F.FAMILIES[name]
    obj = F.make_instance(name, 3)
    assert obj.category == name and obj.part_names == fam.parts and obj.density == fam.density
    assert obj.num_components == len(obj.pieces)
    assert {p.part for p in obj.pieces} == set(range(len(fam.parts)))  # every part has a piece
    assert obj.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    for k, piece in enumerate(obj.pieces):
        assert piece.kind in ("box", "cylinder", "capsule", "hull")
        mesh = P.piece_mesh(piece)
        assert _closed(mesh), (name, k)
        assert P.mesh_volume(mesh)[0] > 0, (name, k)
        planes = ConvexHull(mesh.vertices).equations
        assert (mesh.vertices @ planes[:, :3].T + planes[:, 3]).max() < 1e-9, (name, k)  # convex
        component = obj.component(k)
        assert np.allclose(_sorted_rows(component.vertices), _sorted_rows(mesh.vertices), atol=1e-12)
        assert np.all(obj.triangle_parts[obj.triangle_components == k] == piece.part)
    colors = np.asarray([s.color for s in obj.styles])
    gaps = np.linalg.norm(colors[:, None] - colors[None], axis=-1) + 9 * np.eye(len(colors))
    assert gaps.min() >= 0.3  # a colour featurizer tells the parts apart


@pytest.mark.parametrize("name", list(F.FAMILIES))
def test_sizes_fall_in_the_family_ranges_and_the_seed_decides_the_instance(name):
    fam = F.FAMILIES[name]
    objs = [F.make_instance(name, s) for s in SEEDS]
    for seed, obj in zip(SEEDS, objs):
        size = np.ptp(obj.vertices, axis=0)
        for axis, (low, high) in enumerate(fam.extent):
            assert low <= size[axis] <= high, (name, seed, axis, size)
        dims = F.draw_dims(name, seed)
        assert all(low <= dims[key] <= high for key, low, high in fam.dims)
    for a in range(len(objs)):
        for b in range(a + 1, len(objs)):
            va, vb = objs[a].vertices, objs[b].vertices
            assert va.shape != vb.shape or not np.allclose(va, vb), (name, SEEDS[a], SEEDS[b])
    assert F.make_instance(name, 7) is objs[2]  # cached
    rebuilt = F._build.__wrapped__(name, 7)
    assert np.array_equal(rebuilt.vertices, objs[2].vertices) and rebuilt.styles == objs[2].styles


def _chord(planes, point, direction):
    """Merged intervals of t where point + t·direction is inside the union of convex pieces
    (each given by its hull's outward planes n·x + c <= 0)."""
    spans = []
    for eq in planes:
        rate, value = eq[:, :3] @ direction, eq[:, :3] @ point + eq[:, 3]
        if np.any((np.abs(rate) < 1e-12) & (value > 0)):
            continue
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -value / rate
        lo = np.max(t[rate < -1e-12], initial=-np.inf)
        hi = np.min(t[rate > 1e-12], initial=np.inf)
        if lo < hi:
            spans.append([lo, hi])
    merged = []
    for lo, hi in sorted(spans):
        if merged and lo <= merged[-1][1] + 1e-9:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    return merged


def _pinch_directions(piece):
    """A box's three axes; a cylinder's or capsule's axis and eight directions across it."""
    axes = piece.pose[:3, :3]
    if piece.kind == "box":
        return axes.T
    ang = np.arange(8) * np.pi / 8
    return np.concatenate([axes[:, 2][None], np.cos(ang)[:, None] * axes[:, 0] + np.sin(ang)[:, None] * axes[:, 1]])


def _pinch_width(obj, part, clearance=0.008):
    """Narrowest material a parallel gripper can close on across ``part``: a line through a piece
    centre, along one of that piece's axes or across it, crosses one stretch of the object with
    ``clearance`` metres of free space on both sides for the fingers."""
    planes = [ConvexHull(P.piece_mesh(p).vertices).equations for p in obj.pieces]
    best = np.inf
    for piece in (p for p in obj.pieces if p.part == obj.part_index(part)):
        for direction in _pinch_directions(piece):
            spans = _chord(planes, piece.pose[:3, 3], direction)
            for k, (lo, hi) in enumerate(spans):
                if lo <= 0 <= hi:
                    free_below = k == 0 or spans[k - 1][1] < lo - clearance
                    free_above = k == len(spans) - 1 or spans[k + 1][0] > hi + clearance
                    if free_below and free_above:
                        best = min(best, hi - lo)
    return best


@pytest.mark.parametrize("name", list(F.FAMILIES))
def test_asked_parts_are_pinchable_by_an_8cm_gripper(name):
    for seed in (0, 1000):
        obj = F.make_instance(name, seed)
        for part in F.FAMILIES[name].asked_parts:
            assert _pinch_width(obj, part) < 0.075, (name, seed, part)


def test_the_pinch_test_rejects_a_tool_case_body():
    assert _pinch_width(F.make_instance("tool_case", 0), "body") > 0.085  # wider than any 2F-85 opening


def test_masses_are_plausible():
    for name, (low, high) in PLAUSIBLE_KG.items():
        for seed in SEEDS:
            assert low <= P.mass(F.make_instance(name, seed)) <= high, (name, seed)


@pytest.mark.parametrize("name", list(F.FAMILIES))
def test_rest_poses_stand_the_centre_of_mass_over_their_support_on_z0(name):
    fam = F.FAMILIES[name]
    for seed in (0, 1001):
        obj = F.make_instance(name, seed)
        poses = F.rest_poses(obj, lying=fam.can_lie)
        assert poses[0].kind == "upright" and np.array_equal(poses[0].transform, np.eye(4))
        assert any(p.kind == "lying" for p in poses) == fam.can_lie
        com = P.center_of_mass(obj)
        for pose in poses:
            v = transform_points(pose.transform, obj.vertices)
            assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9)
            support = v[v[:, 2] < 1e-6, :2]
            c = transform_points(pose.transform, com[None])[0, :2]
            # The centre of mass stays over the support however it is nudged by 2 mm.
            ring = c + 0.002 * np.stack([np.cos(np.arange(16) * np.pi / 8), np.sin(np.arange(16) * np.pi / 8)], 1)
            assert np.all(Delaunay(support).find_simplex(ring) >= 0), (name, seed, pose.kind)
            assert pose.margin >= 0.002 and pose.support_area > 0
        lying = [p.transform[:3, :3] for p in poses if p.kind == "lying"]
        for a in range(len(lying)):  # distinct rests turn the object differently
            assert abs(np.trace(lying[a]) - 3) > 1e-3
            for b in range(a + 1, len(lying)):
                assert not np.allclose(lying[a], lying[b], atol=1e-3)


def test_make_scene_places_objects_in_their_rests_and_rejects_floating_ones():
    obj = F.make_instance("hammer", 2)
    lying = [p for p in F.rest_poses(obj) if p.kind == "lying"][0]
    scene = S.make_scene([obj], seed=4, intrinsics=TINY, rests=[lying.transform])
    world = transform_points(scene.objects[0].object_to_world, obj.vertices)
    assert world[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert np.ptp(world[:, 2]) < 0.05  # lying, not standing (the hammer is ~30 cm tall upright)
    with pytest.raises(InputError, match=r"rests\[0\]"):
        S.make_scene([obj], seed=4, intrinsics=TINY, rests=[P.translation(z=0.1)])
    with pytest.raises(InputError, match="rests"):
        S.make_scene([obj], seed=4, intrinsics=TINY, rests=[])


def test_bad_family_seed_and_split_raise_input_errors():
    with pytest.raises(InputError, match="spoon"):
        F.make_instance("spoon", 0)
    with pytest.raises(InputError, match="-1"):
        F.make_instance("mug", -1)
    with pytest.raises(InputError, match="1.5"):
        F.make_instance("mug", 1.5)
    with pytest.raises(InputError, match="valid"):
        PR.split_families("valid")
    with pytest.raises(InputError, match="valid"):
        PR.annotated_instance("mug", "valid")
    with pytest.raises(InputError, match="spoon"):
        PR.annotated_instance("spoon", "train")
    with pytest.raises(InputError, match="tool_case"):
        PR.annotated_instance("tool_case", "train")
    with pytest.raises(InputError, match="valid"):
        PR.split_cases("valid", scenes=1)  # at the call, before any rendering
    with pytest.raises(InputError, match="scenes"):
        PR.split_cases("train", scenes=-2)


# -- splits and cases -----------------------------------------------------------------------------


def test_splits_obey_the_seed_and_family_rules():
    assert PR.split_families("train") == F.TRAIN_FAMILIES
    assert set(PR.split_families("heldout")) == set(F.FAMILIES)
    for split in PR.SPLITS:
        for name in PR.split_families(split):
            assert PR.annotated_instance(name, split).name == f"{name}_{PR.ANNOTATED_SEED[split]}"
    families, seconds, objects = {s: set() for s in PR.SPLITS}, {s: 0 for s in PR.SPLITS}, {s: 0 for s in PR.SPLITS}
    for split in PR.SPLITS:
        for index in range(40):
            plan = PR.plan_scene(split, index)
            assert 1 <= len(plan.families) <= 4 and len(set(plan.families)) == len(plan.families)
            for name, seed, annotated, kind in zip(plan.families, plan.seeds, plan.annotated, plan.pose_kinds):
                assert (seed < 1000) == (split == "train")
                assert annotated == (seed == PR.ANNOTATED_SEED[split])
                assert kind == "upright" or F.FAMILIES[name].can_lie
            families[split] |= set(plan.families)
            seconds[split] += sum(not a for a in plan.annotated)
            objects[split] += len(plan.families)
    assert families["train"] == set(F.TRAIN_FAMILIES)  # held-out families never in train
    assert set(F.HELDOUT_FAMILIES) <= families["heldout"]
    for split in PR.SPLITS:
        assert 0.35 <= seconds[split] / objects[split] <= 0.65
        assert 2.1 <= objects[split] / 40 <= 2.9


def test_48_scenes_ask_for_at_least_200_cases_per_split():
    for split in PR.SPLITS:
        assert sum(PR.plan_scene(split, i).num_asked for i in range(48)) >= 200


def _key(case):
    return (case.scene_index, case.target_object, case.family, case.instance_seed, case.annotated, case.part,
            case.part_name, case.pose_kind)


def test_split_cases_are_deterministic_visible_and_as_planned():
    need = round(150 * 160 * 120 / (640 * 480))
    for split in PR.SPLITS:
        cases = list(PR.split_cases(split, scenes=4, seed=5, intrinsics=TINY))
        again = list(PR.split_cases(split, scenes=4, seed=5, intrinsics=TINY))
        assert [_key(c) for c in cases] == [_key(c) for c in again]
        assert all(np.array_equal(a.scene.depth, b.scene.depth) for a, b in zip(cases, again))
        planned = sum(PR.plan_scene(split, i, 5).num_asked for i in range(4))
        assert 0.8 * planned <= len(cases) <= planned
        for c in cases:
            obj = c.scene.objects[c.target_object].object
            assert (obj.category, obj.name) == (c.family, f"{c.family}_{c.instance_seed}")
            assert c.part_name == obj.part_names[c.part] and c.part_name in F.FAMILIES[c.family].asked_parts
            assert (c.scene.part_mask(c.target_object, c.part) & (c.scene.depth > 0)).sum() >= need
        other = list(PR.split_cases(split, scenes=4, seed=6, intrinsics=TINY))
        assert [_key(c) for c in other] != [_key(c) for c in cases]


def test_distractors_are_extra_objects_no_case_asks_about():
    cases = list(PR.split_cases("train", scenes=2, seed=1, intrinsics=TINY, distractors=True))
    plans = [PR.plan_scene("train", i, 1, distractors=True) for i in range(2)]
    for c in cases:
        plan = plans[c.scene_index]
        assert len(c.scene.objects) == len(plan.families) + len(plan.distractor_seeds)
        assert c.target_object < len(plan.families)
        assert all(o.category == "distractor" for o in c.scene.objects[len(plan.families):])
    assert all(1 <= len(p.distractor_seeds) <= 2 for p in plans)


@pytest.mark.parametrize("name", list(F.FAMILIES))
def test_exemplar_views_and_scribbles_of_the_annotated_instances(name):
    obj = PR.annotated_instance(name, "heldout")
    views = S.exemplar_views(obj, 5, seed=0, intrinsics=TINY)
    for view in views:
        mask = view.mask(0)
        assert mask.sum() > 0.02 * mask.size  # fills a good part of the frame
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())  # all in view
    for part in F.FAMILIES[name].asked_parts:
        pixels = [int(v.part_mask(0, part).sum()) for v in views]
        assert sum(p >= 10 for p in pixels) >= 3, (name, part, pixels)
        view = views[int(np.argmax(pixels))]
        scribble = S.scribbles_from_parts(view, part, seed=1)
        assert scribble.any() and not (scribble & ~view.part_mask(0, part)).any()


# -- depth noise ----------------------------------------------------------------------------------


def _tilted_plane(theta_deg):
    """Depth 1 m everywhere with normals at ``theta_deg`` from each pixel's viewing ray."""
    rays = R.pixel_rays(TINY).astype(np.float64)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    side = np.cross(rays, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    t = np.deg2rad(theta_deg)
    normals = -np.cos(t) * rays + np.sin(t) * side
    return np.ones((TINY.height, TINY.width), np.float32), normals.astype(np.float32)


def test_depth_noise_follows_its_model():
    noise = PR.DepthNoise()
    assert noise.sigma(0.8) == pytest.approx(0.0012 + 0.0019 * 0.16)
    depth, normals = _tilted_plane(30.0)
    assert np.allclose(PR.grazing_angle(normals, TINY), 30.0, atol=1e-3)
    noisy = PR.noisy_depth(depth, normals, TINY, seed=3)
    assert np.all(noisy > 0)  # nothing dropped at 30°
    z = (noisy - 1.0) / noise.sigma(1.0)
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1) < 0.05
    assert np.array_equal(noisy, PR.noisy_depth(depth, normals, TINY, seed=3))
    assert not np.array_equal(noisy, PR.noisy_depth(depth, normals, TINY, seed=4))
    for theta, lost in ((65.0, 0.0), (77.5, 0.5), (87.0, 1.0)):  # the ramp runs from 70° to 85°
        frac = (PR.noisy_depth(*_tilted_plane(theta), TINY, seed=3) == 0).mean()
        assert frac == pytest.approx(lost, abs=0.05), theta
    with pytest.raises(InputError, match="drop"):
        PR.DepthNoise(drop_start_deg=80.0, drop_end_deg=60.0)


def test_scene_depth_noise_touches_valid_pixels_only_and_can_be_turned_off():
    clean = next(PR.split_cases("train", scenes=1, seed=2, intrinsics=TINY, depth_noise=False)).scene
    noisy = next(PR.split_cases("train", scenes=1, seed=2, intrinsics=TINY)).scene
    assert np.array_equal(clean.rgb, noisy.rgb) and np.array_equal(clean.part_ids, noisy.part_ids)
    assert np.all(noisy.depth[clean.depth == 0] == 0)
    kept = (clean.depth > 0) & (noisy.depth > 0)
    error = np.abs(noisy.depth - clean.depth)[kept]
    assert np.mean(error > 0) > 0.95 and np.all(error < 6 * PR.DepthNoise().sigma(clean.depth[kept]))
    theta = PR.grazing_angle(clean.normals, TINY)
    assert np.all(noisy.depth[(clean.depth > 0) & (theta > 85.0)] == 0)  # grazing pixels dropped
    assert np.all(noisy.depth[(clean.depth > 0) & (theta < 70.0)] > 0)
    rerendered = S.compose_scene(
        [o.object for o in clean.objects], np.stack([o.object_to_world for o in clean.objects]),
        clean.camera_pose, TINY, backdrop=PR.TABLE,
    )
    assert np.array_equal(rerendered.depth, clean.depth)  # depth_noise=False is the renderer's depth
