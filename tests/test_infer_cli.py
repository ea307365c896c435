"""`vimex infer` on files: every user mistake ends with one line and exit code 2; a generated
scene written to PNG files runs end to end (slow: it compiles the engine)."""

import json

import cv2
import numpy as np
import pytest

from vimex_jax import outputs
from vimex_jax.cli import main
from vimex_jax.cli.infer_cmd import read_masks

H, W = 60, 80
INTR = {"fx": 80.0, "fy": 80.0, "cx": 40.0, "cy": 30.0, "width": W, "height": H}


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A valid rgb / depth / intrinsics set, and a saved task (classical featurizer identity)."""
    from vimex_jax.features.registry import make_featurizer
    from vimex_jax.task import TaskDescription

    d = tmp_path_factory.mktemp("infer")
    rgb = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    cv2.imwrite(str(d / "rgb.png"), rgb)
    cv2.imwrite(str(d / "depth.png"), np.full((H, W), 700, np.uint16))
    cv2.imwrite(str(d / "depth_small.png"), np.full((H - 10, W), 700, np.uint16))
    cv2.imwrite(str(d / "depth_empty.png"), np.zeros((H, W), np.uint16))
    (d / "cam.json").write_text(json.dumps(INTR))
    (d / "cam_other.json").write_text(json.dumps(dict(INTR, width=640, height=480)))
    ident = make_featurizer("classical").identity()
    rng = np.random.default_rng(1)
    p = ident["grid"][0] * ident["grid"][1]

    def unit(x):
        return x / np.linalg.norm(x, axis=-1, keepdims=True)

    task = TaskDescription(ident)
    task.add_object("cup")
    task.add_positive("cup", unit(rng.normal(size=(2, ident["dim"]))), unit(rng.normal(size=(2, p, ident["dim"]))),
                      ["a.png", "b.png"])
    task.save(d / "classical.task")
    other = dict(ident, name="dinov2_vits14", dim=384)
    task = TaskDescription(other)
    task.add_object("cup")
    task.add_positive("cup", unit(rng.normal(size=(1, 384))), unit(rng.normal(size=(1, p, 384))), ["a.png"])
    task.save(d / "dinov2.task")
    (d / "masks.json").write_text("[{\"segmentation\": 5}]")
    (d / "frames").mkdir()
    for name in ("f0.png", "f1.png"):  # a folder of two frames: rgb and depth in one place
        cv2.imwrite(str(d / "frames" / name), np.full((H, W), 700, np.uint16))
    (d / "empty").mkdir()
    return d


def run(capsys, d, **over):
    args = {"--task": d / "classical.task", "--rgb": d / "rgb.png", "--depth": d / "depth.png",
            "--intrinsics": d / "cam.json", "--out": d / "out"}
    args.update({k: v for k, v in over.items() if v is not None})
    argv = ["infer"] + [str(x) for kv in args.items() for x in kv]
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


@pytest.mark.parametrize("over, message", [
    ({"--rgb": "missing.png"}, "missing.png: no such file"),
    ({"--depth": "depth_small.png"}, "is 80x50 (W x H) but --rgb"),
    ({"--depth": "depth_empty.png"}, "has no valid pixel"),
    ({"--intrinsics": "cam_other.json"}, "are for 640x480 images but --rgb"),
    ({"--intrinsics": "nope.json"}, "does not exist"),
    ({"--task": "no.task"}, "no such task description"),
    ({"--masks": "masks.json"}, "entry 0 has no 'segmentation'"),
    ({"--task": "dinov2.task", "--featurizer": "classical"}, "the task was built with featurizer 'dinov2_vits14'"),
    ({"--task": "dinov2.task"}, "no converted weights for dinov2_vits14"),
    ({"--depth-scale": "-1"}, "--depth-scale must be a positive number"),
    ({"--scale-range": "2"}, "--scale-range: RegisterConfig scale_range must lie in [0, 1], got 2.0"),
    ({"--rgb": "frames"}, "--rgb gives 2 frame(s) but --depth gives 1"),
    ({"--rgb": "frames", "--depth": "frames", "--masks": "masks.json"}, "--masks is for a single frame, but 2 frames"),
    ({"--rgb": "frames", "--depth": "empty"}, "empty: no files (.png, .tif, .tiff, .npy) in this folder"),
])
def test_user_mistakes_end_with_one_line(capsys, files, over, message):
    over = {k: (files / v if k in ("--rgb", "--depth", "--intrinsics", "--task", "--masks") else v)
            for k, v in over.items()}
    rc, err = run(capsys, files, **over)
    assert rc == 2
    assert len(err) == 1, err
    assert err[0].startswith("vimex infer: error: ") and message in err[0], err[0]


def test_read_masks_from_rle_polygons_and_a_folder(tmp_path):
    from pycocotools import mask as coco_mask

    m = np.zeros((H, W), bool)
    m[10:20, 30:50] = True
    rle = coco_mask.encode(np.asfortranarray(m.astype(np.uint8)))
    rle["counts"] = rle["counts"].decode()
    poly = [[30, 10, 50, 10, 50, 20, 30, 20]]
    (tmp_path / "m.json").write_text(json.dumps({"annotations": [{"segmentation": rle}, {"segmentation": poly}]}))
    got = read_masks(str(tmp_path / "m.json"), (H, W))
    np.testing.assert_array_equal(got[0], m)
    assert abs(int(got[1].sum()) - int(m.sum())) <= 40  # rasterised polygon: the same box up to its border
    (tmp_path / "dir").mkdir()
    cv2.imwrite(str(tmp_path / "dir" / "a.png"), m.astype(np.uint8) * 255)
    np.testing.assert_array_equal(read_masks(str(tmp_path / "dir"), (H, W))[0], m)


@pytest.mark.slow
def test_infer_on_a_generated_scene_written_to_png(tmp_path, capsys):
    from vimex_jax import demo
    from vimex_jax.features.registry import make_featurizer
    from vimex_jax.sim import make_scene

    config = demo.DemoConfig(instances=("mug_red",), image_size=(240, 320), views=3, backgrounds=4, particles=128,
                             scan_labels=True)
    described = demo.build_task(make_featurizer("classical"), config)
    mug = described.task.objects["mug"]
    assert list(mug.scan.parts) == list(mug.parts)  # the scribbles labelled the scan
    handle = np.asarray(mug.scan.parts["handle"])
    assert 0.05 < np.mean(handle > 0.5) < 0.3  # the handle is a small share of the mug's surface
    demo.save_store(tmp_path / "negs.store", described)
    described.task.save(tmp_path / "mug.task")
    # A sequence of two frames, as folders: one engine, outputs per frame.
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    for stem, seed in (("scene", 4), ("later", 5)):
        scene = make_scene(["mug_red"], seed=seed, intrinsics=config.intrinsics)
        cv2.imwrite(str(tmp_path / "rgb" / f"{stem}.png"), cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(tmp_path / "depth" / f"{stem}.png"), np.round(scene.depth * 1000).astype(np.uint16))
    (tmp_path / "cam.json").write_text(json.dumps(scene.intrinsics._asdict()))
    rc = main(["infer", "--task", str(tmp_path / "mug.task"), "--rgb", str(tmp_path / "rgb"),
               "--depth", str(tmp_path / "depth"), "--intrinsics", str(tmp_path / "cam.json"),
               "--out", str(tmp_path / "out"), "--particles", "128", "--max-proposals", "4"])
    text = capsys.readouterr().out
    assert rc == 0
    # Sorted by name: "later" first; each frame's time printed, each frame's files written.
    assert "frame 1/2 later.png: " in text and "frame 2/2 scene.png: " in text
    assert (tmp_path / "out" / "later_grasps.json").is_file()
    assert "detection 0: mug" in text and "scan fitted" in text  # the demo task keeps the mug's scan
    grasps = outputs.read_grasps_json(tmp_path / "out" / "scene_grasps.json")
    assert grasps and {g.part for g in grasps} <= {"body", "handle"}
    arr = np.load(tmp_path / "out" / "scene_graspnet.npy")
    assert arr.shape == (len(grasps), 17)
    np.testing.assert_allclose(outputs.from_graspnet(arr).poses, np.stack([g.pose for g in grasps]), atol=1e-9)
    for name in ("scene_detections.png", "scene_grasps.png", "scene_scene.ply", "scene_0_mug_handle_field.png"):
        assert (tmp_path / "out" / name).is_file(), name
