"""`vimex describe` on generated photos, masks and scribbles, through vimex_jax.cli.main."""

import json

import cv2
import numpy as np
import pytest

from vimex_jax import cli, scribbles
from vimex_jax.features.registry import make_featurizer
from vimex_jax.task import DEFAULT_K, TaskDescription


def mug(rng, h=96, w=80):
    """A red body and a blue-striped handle on black; returns (rgb, mask, handle mask)."""
    img = np.zeros((h, w, 3), np.uint8)
    y0, x0 = rng.integers(8, 16, size=2)
    body = np.zeros((h, w), bool)
    body[y0:y0 + 50, x0:x0 + 36] = True
    handle = np.zeros((h, w), bool)
    handle[y0 + 12:y0 + 38, x0 + 36:x0 + 50] = True
    img[body] = (200, 40, 30) + rng.integers(0, 20, size=3)
    img[handle] = (30, 60, 210)
    img[handle & (np.arange(h)[:, None] % 4 < 2)] = (240, 240, 250)
    return img, body | handle, handle


def write_rgb(path, rgb):
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("describe")
    rng = np.random.default_rng(0)
    for d in ("photos/mug", "masks", "scribbles/mug/handle", "scribbles/mug/body", "negs"):
        (root / d).mkdir(parents=True)
    handles = {}
    for i in range(3):
        rgb, mask, handle = mug(rng)
        write_rgb(root / "photos" / "mug" / f"mug_{i}.png", rgb)
        cv2.imwrite(str(root / "masks" / f"mug_{i}.png"), mask.astype(np.uint8) * 255)
        handles[f"mug_{i}"] = handle
    for i in (0, 2):
        cv2.imwrite(str(root / "scribbles/mug/handle" / f"mug_{i}.png"), handles[f"mug_{i}"].astype(np.uint8))
    (root / "scribbles/mug/body/mug_1.json").write_text(json.dumps(
        {"image": "mug_1.png", "part": "body", "strokes": [{"points": [[25, 30], [40, 55]], "width": 8}]}))
    for i in range(6):
        noise = rng.integers(0, 255, size=(64, 64, 3), dtype=np.uint8)
        write_rgb(root / "negs" / f"n{i}.png", cv2.GaussianBlur(noise, (0, 0), 1 + i))
    return root


def run(capsys, *argv):
    rc = cli.main(["describe", *map(str, argv)])
    out, err = capsys.readouterr()
    return rc, out, err


def reference(folders):
    """Positives and part descriptors computed with the library directly."""
    from vimex_jax import io

    f = make_featurizer("classical")
    geom = scribbles.PatchGeometry.of(f)
    rows = {}
    for p in io.list_images(folders / "photos" / "mug"):
        rgb = io.read_rgb(p)
        mask = io.read_mask(folders / "masks" / p.name)
        d, t = f.describe(rgb[None], mask[None])
        rows[p.stem] = (rgb, mask, np.asarray(d.glb[0]), np.asarray(d.spatial[0]),
                        type(t)(*(np.asarray(x[0]) for x in t)))
    parts = {}
    for part, files in scribbles.find_scribbles(folders / "scribbles", "mug").items():
        parts[part] = np.concatenate([
            scribbles.part_descriptors(rows[s][3], scribbles.read_scribble(fp, rows[s][0].shape[:2]), rows[s][4], geom,
                                       mask=rows[s][1])
            for s, fp in files.items()])
    return f, rows, parts


def test_describe_builds_and_shows_a_task(folders, tmp_path, capsys):
    out = tmp_path / "mug.task"
    rc, stdout, err = run(capsys, "--images", folders / "photos" / "mug", "--masks", folders / "masks",
                          "--scribbles", folders / "scribbles", "--out", out)
    assert rc == 0, err
    assert "no --negatives store: c_mean = 0" in err
    f, rows, parts = reference(folders)
    task = TaskDescription.load(out, expect_featurizer=f.identity())
    obj = task.objects["mug"]  # the object is named after the --images folder by default
    assert obj.image_names == ["mug_0.png", "mug_1.png", "mug_2.png"]
    np.testing.assert_allclose(obj.glb, np.stack([r[2] for r in rows.values()]), atol=1e-6)
    np.testing.assert_allclose(obj.spatial[1], rows["mug_1"][3].reshape(-1, f.dim), atol=1e-6)
    assert list(obj.parts) == ["body", "handle"]
    for name, want in parts.items():
        np.testing.assert_allclose(obj.parts[name].descriptors, want, atol=1e-6)
        np.testing.assert_allclose(obj.parts[name].mean, want.mean(0), atol=1e-6)
        assert obj.parts[name].c_A == 0.0
    assert task.c_mean == 0.0 and obj.k == DEFAULT_K and obj.negatives is None and obj.memory is None
    # The handle scribble is the whole handle: it must select handle patches, not body ones.
    handle_score = obj.parts["handle"].mean @ obj.parts["handle"].mean
    assert handle_score > obj.parts["handle"].mean @ obj.parts["body"].mean

    rc, stdout, err = run(capsys, "--show", out)
    assert rc == 0, err
    assert "object 'mug': 3 positive(s), K = 5" in stdout
    assert f"part 'handle': {len(parts['handle'])} descriptor(s), c_A 0.000000" in stdout
    assert "format version 1" in stdout and "classical" in stdout and "memory: none" in stdout
    assert "negatives: none" in stdout


def test_describe_with_a_negative_store_and_cross_validation(folders, tmp_path, capsys):
    from vimex_jax.recognition import stats
    from vimex_jax.recognition.store import NegativeStore

    store = tmp_path / "negs.store"
    # 56-pixel crops (4x4 patches) keep the cross-validation's transports cheap on a CPU.
    small = ("--image-size", "56")
    assert cli.main(["negatives", "build", str(folders / "negs"), "--out", str(store), "--quiet", *small]) == 0
    capsys.readouterr()
    out = tmp_path / "mug.task"
    rc, stdout, err = run(capsys, "--images", folders / "photos" / "mug", "--masks", folders / "masks", "--object", "mug",
                          "--scribbles", folders / "scribbles", "--negatives", store, "--cross-validate", *small,
                          "--min-coverage", "0.05", "--out", out)
    assert rc == 0, err
    assert "warning" not in err
    neg = NegativeStore.open(store)
    task = TaskDescription.load(out)
    obj = task.objects["mug"]
    assert task.c_mean == pytest.approx(stats.c_mean(neg.stats), rel=1e-12)
    for part in obj.parts.values():
        assert part.c_A == pytest.approx(float(part.mean.astype(np.float64) @ stats.m_bar(neg.stats)), rel=1e-5, abs=1e-7)
    assert obj.negatives.count == 6 and obj.negatives.featurizer == neg.featurizer_identity
    assert obj.k_curve and obj.k in [k for k, _ in obj.k_curve]
    assert obj.k == max(obj.k_curve, key=lambda ka: (ka[1], -ka[0]))[0]
    rc, stdout, _ = run(capsys, "--show", out)
    assert f"negatives: {obj.negatives.path} (6 images)" in stdout and "(cross-validated)" in stdout

    # A second object joins the same task; a store of another featurizer is refused.
    rc, _, err = run(capsys, "--images", folders / "photos" / "mug", "--object", "cup", "--k", "2", *small, "--out", out)
    assert rc == 0, err
    assert list(TaskDescription.load(out).objects) == ["mug", "cup"]
    rc, _, err = run(capsys, "--images", folders / "photos" / "mug", "--negatives", store, "--image-size", "112",
                     "--out", tmp_path / "other.task")
    assert rc == 2 and len(err.strip().splitlines()) == 1
    assert "store was built with another featurizer" in err and "image_size: 56 vs 112" in err


def one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vimex describe: error: "), err
    return lines[0]


def test_errors_exit_2_with_one_line(folders, tmp_path, capsys):
    rc, _, err = run(capsys, "--images", tmp_path / "nope", "--out", tmp_path / "t")
    assert rc == 2 and "nope" in one_error_line(err) and "not a directory" in err

    bad = tmp_path / "scribbles"
    (bad / "mug" / "handle").mkdir(parents=True)
    cv2.imwrite(str(bad / "mug" / "handle" / "mug_9.png"), np.ones((96, 80), np.uint8))
    rc, _, err = run(capsys, "--images", folders / "photos" / "mug", "--object", "mug", "--scribbles", bad,
                     "--out", tmp_path / "t")
    assert rc == 2 and "mug_9.png" in one_error_line(err) and "not among the images" in err

    out = tmp_path / "t"
    assert run(capsys, "--images", folders / "photos" / "mug", "--out", out)[0] == 0
    rc, _, err = run(capsys, "--images", folders / "photos" / "mug", "--image-size", "112", "--out", out)
    assert rc == 2 and "built with featurizer" in one_error_line(err) and "image_size: 224 vs 112" in err

    rc, _, err = run(capsys, "--show", tmp_path / "missing.task")
    assert rc == 2 and "no such task" in one_error_line(err)
    rc, _, err = run(capsys, "--out", out)
    assert rc == 2 and "--images DIR is required" in one_error_line(err)


def test_help_states_the_default_k():
    from vimex_jax.cli import describe_cmd

    assert describe_cmd.DEFAULT_K == DEFAULT_K
    assert f"K defaults to {DEFAULT_K}" in describe_cmd.DESCRIPTION.format(k=DEFAULT_K)


def sphere_view(root, radius=0.05, dist=0.3, size=96, f=150.0):
    """A textured sphere seen from a camera at distance ``dist``: RGB, mask and exact depth."""
    c = (size - 1) / 2
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    d = np.stack([(u - c) / f, (v - c) / f, np.ones_like(u)], axis=-1)
    # |t d - (0, 0, dist)|² = r²  →  a t² - 2 dist t + dist² - r² = 0 (nearest root).
    a = np.sum(d * d, axis=-1)
    disc = dist**2 - a * (dist**2 - radius**2)
    hit = disc > 0
    t = np.where(hit, (dist - np.sqrt(np.where(hit, disc, 0))) / a, 0.0)
    depth = np.where(hit, t, 0.0).astype(np.float32)  # z of the hit point, since d_z = 1
    rgb = np.zeros((size, size, 3), np.uint8)
    rgb[hit] = (40, 160, 60)
    rgb[hit & ((u.astype(int) // 6 + v.astype(int) // 6) % 2 == 0)] = (230, 220, 40)
    write_rgb(root / "v0.png", rgb)
    cv2.imwrite(str(root / "v0_mask.png"), hit.astype(np.uint8) * 255)
    np.save(root / "v0_depth.npy", depth)
    pose = np.eye(4)
    pose[2, 3] = dist  # world origin (the sphere's centre) sits `dist` in front of the camera
    (root / "cameras.json").write_text(json.dumps({
        "intrinsics": {"fx": f, "fy": f, "cx": c + 0.5, "cy": c + 0.5, "width": size, "height": size},
        "views": [{"image": "v0.png", "depth": "v0_depth.npy", "mask": "v0_mask.png", "world_to_camera": pose.tolist()}],
    }))


def test_describe_with_memory_from_a_scanned_mesh(folders, tmp_path, capsys):
    import open3d as o3d

    from vimex_jax import io, memory
    from vimex_jax.geometry import camera

    views = tmp_path / "views"
    views.mkdir()
    sphere_view(views)
    mesh_path = tmp_path / "sphere.ply"
    o3d.io.write_triangle_mesh(str(mesh_path), o3d.geometry.TriangleMesh.create_sphere(0.05, resolution=8))
    out = tmp_path / "t"
    rc, stdout, err = run(capsys, "--images", folders / "photos" / "mug", "--memory", mesh_path, "--views", views,
                          "--out", out)
    assert rc == 0, err
    mem = TaskDescription.load(out).objects["mug"].memory
    valid = np.asarray(mem.valid)
    assert 0 < valid.sum() < len(valid)  # the far side of the sphere is not seen by the one view
    # Antipodal distance of a sphere is its diameter (less a little for the tessellation).
    np.testing.assert_allclose(np.asarray(mem.metadata)[valid, 0], 0.1, rtol=0.05)
    # Same records as the library computes directly.
    f = make_featurizer("classical")
    rgb, mask = io.read_rgb(views / "v0.png"), io.read_mask(views / "v0_mask.png")
    d, t = f.describe(rgb[None], mask[None])
    doc = json.loads((views / "cameras.json").read_text())
    view = memory.PosedView(np.asarray(d.spatial[0]), type(t)(*(x[0] for x in t)),
                            camera.intrinsics_from(doc["intrinsics"]),
                            np.asarray(doc["views"][0]["world_to_camera"], np.float32), io.read_depth(views / "v0_depth.npy"))
    want = memory.memory_from_mesh(o3d.io.read_triangle_mesh(str(mesh_path)), [view])
    np.testing.assert_array_equal(valid, np.asarray(want.valid))
    np.testing.assert_allclose(mem.descriptors, np.asarray(want.descriptors), atol=1e-6)
    # The scan's samples carry the same view's descriptors (the far half is unseen).
    obj = TaskDescription.load(out).objects["mug"]
    scan = memory.vertex_descriptors(obj.scan.points, [view])
    assert 0.2 < obj.scan.seen.mean() < 0.8
    np.testing.assert_array_equal(obj.scan.seen, np.asarray(scan.visible))
    np.testing.assert_allclose(obj.scan.descriptors, np.asarray(scan.descriptors), atol=1e-6)
    rc, stdout, _ = run(capsys, "--show", out)
    assert f"memory: {valid.sum()} record(s) of 1 metadata value(s)" in stdout
    assert f", {int(obj.scan.seen.sum())} with descriptors" in stdout


def test_scribbles_on_a_posed_photo_label_the_scans_parts(tmp_path, capsys):
    import open3d as o3d

    views = tmp_path / "views"
    views.mkdir()
    sphere_view(views)
    photos = tmp_path / "photos" / "ball"
    photos.mkdir(parents=True)
    (photos / "v0.png").write_bytes((views / "v0.png").read_bytes())  # the posed photo is a positive too
    hit = cv2.imread(str(views / "v0_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    rows = np.arange(hit.shape[0])[:, None]
    for part, where in (("top", rows < 40), ("bottom", rows > 56)):
        (tmp_path / "scribbles" / "ball" / part).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "scribbles" / "ball" / part / "v0.png"), (hit & where).astype(np.uint8))
    mesh_path = tmp_path / "sphere.ply"
    o3d.io.write_triangle_mesh(str(mesh_path), o3d.geometry.TriangleMesh.create_sphere(0.05, resolution=16))
    out = tmp_path / "t"
    args = ("--images", photos, "--memory", mesh_path, "--views", views, "--out", out, "--label-scan")
    rc, _, err = run(capsys, *args[:2], "--scribbles", tmp_path / "scribbles", *args[2:])
    assert rc == 0, err
    obj = TaskDescription.load(out).objects["ball"]
    y, z = np.asarray(obj.scan.points)[:, 1], np.asarray(obj.scan.points)[:, 2]
    top, bottom = obj.scan.parts["top"], obj.scan.parts["bottom"]
    # Image rows grow with camera y (world y here): the top strokes lie at y < -1 cm on the seen
    # (z < 0) side, the bottom strokes at y > 1 cm.
    front = z < 0
    assert np.mean(top[front & (y < -0.02)] > 0.8) > 0.95 and np.mean(bottom[front & (y > 0.02)] > 0.8) > 0.95
    assert np.all(top[front & (y > 0.02)] < 0.2) and np.all(bottom[front & (y < -0.02)] < 0.2)
    rc, _, _ = run(capsys, *args[:2], "--scribbles", tmp_path / "scribbles", *args[2:-1])  # without the flag
    assert rc == 0 and TaskDescription.load(out).objects["ball"].scan.parts is None
    # A part scribbled on no posed photo cannot label the scan: refused by name, the task kept.
    (tmp_path / "scribbles" / "ball" / "side").mkdir()
    (tmp_path / "photos" / "ball" / "other.png").write_bytes((views / "v0.png").read_bytes())
    cv2.imwrite(str(tmp_path / "scribbles" / "ball" / "side" / "other.png"), hit.astype(np.uint8))
    rc, _, err = run(capsys, *args[:2], "--scribbles", tmp_path / "scribbles", *args[2:])
    assert rc == 2 and "part(s) side are scribbled on no posed photo" in err, err
    assert "side" not in TaskDescription.load(out).objects["ball"].parts
    rc, _, err = run(capsys, *args[:2], *args[2:])
    assert rc == 2 and "--label-scan needs" in err
