"""`vimex demo --quick` end to end through the entry point: files exist and hold what the engine returned."""

import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from vimex_jax import outputs
from vimex_jax.cli import main

GRASP_SIM = Path(__file__).resolve().parent.parent / "benchmarks" / "grasp_sim.py"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """One quick demo scene; every Engine.infer result is recorded for the checks below."""
    from vimex_jax import engine

    out = tmp_path_factory.mktemp("demo")
    results = []
    original = engine.Engine.infer

    def recording(self, *args, **kwargs):
        r = original(self, *args, **kwargs)
        results.append(r)
        return r

    engine.Engine.infer = recording
    stdout = io.StringIO()
    try:
        with contextlib.redirect_stdout(stdout):
            rc = main(["demo", "--quick", "--scenes", "1", "--seed", "1", "--out", str(out)])
    finally:
        engine.Engine.infer = original
    return rc, out, results, stdout.getvalue()


@pytest.mark.slow
def test_demo_writes_everything_and_reports(demo_run):
    rc, out, results, text = demo_run
    assert rc == 0
    assert len(results) == 1
    for name in ("task/manifest.json", "negatives.store", "scene0_detections.png", "scene0_grasps.png",
                 "scene0_grasps.json", "scene0_graspnet.npy", "scene0_scene.ply", "summary.json"):
        assert (out / name).exists(), name
    assert "grasp success:" in text and "scene 0:" in text
    summary = json.loads((out / "summary.json").read_text())
    graded = summary["scenes"][0]["grasps"]
    ok = sum(g["success"] for g in graded)
    assert f"grasp success: {ok}/{len(graded)}" in text
    for g in graded:
        assert g["success"] == (g["antipodal"] and g["collision_free"] and g["on_part"])
    assert [d["object"] for d in summary["scenes"][0]["detections"]] == [d.object for d in results[0]]
    assert [d["scan_fitted"] for d in summary["scenes"][0]["detections"]] == [bool(d.shape.ok) for d in results[0]]


@pytest.mark.slow
def test_demo_pictures_are_images_of_the_scene(demo_run):
    _, out, results, _ = demo_run
    det = cv2.imread(str(out / "scene0_detections.png"))
    grasps = cv2.imread(str(out / "scene0_grasps.png"))
    assert grasps.shape == (240, 320, 3)
    assert det.shape[0] >= 240 and det.shape[1] >= 320
    for i, d in enumerate(results[0]):
        for part in d.part_names:
            img = cv2.imread(str(out / f"scene0_{i}_{d.object}_{part}_field.png"))
            assert img is not None and img.shape == (240, 320, 3)


@pytest.mark.slow
def test_demo_grasp_files_match_the_returned_grasps(demo_run):
    _, out, results, _ = demo_run
    want = outputs.records_from_result(results[0], top=5)
    got = outputs.read_grasps_json(out / "scene0_grasps.json")
    assert len(got) == len(want)
    for a, b in zip(want, got):
        np.testing.assert_allclose(b.pose, a.pose, atol=1e-6)
        assert (b.width, b.part, b.routine, b.object, b.detection) == pytest.approx(
            (a.width, a.part, a.routine, a.object, a.detection))
        assert b.log_weight == pytest.approx(a.log_weight)
    for d in results[0]:  # the JSON holds each part's heaviest grasps, heaviest first
        for part in d.part_names:
            mine = [g for g in got if g.object == d.object and g.part == part and g.detection == results[0].index(d)]
            best = d.best_grasps[part][: len(mine)]
            np.testing.assert_allclose([g.log_weight for g in mine], [g.log_weight for g in best], atol=1e-6)
    arr = np.load(out / "scene0_graspnet.npy")
    assert arr.shape == (len(got), 17)
    back = outputs.from_graspnet(arr)
    np.testing.assert_allclose(back.poses, np.stack([g.pose for g in got]) if got else np.zeros((0, 4, 4)), atol=1e-9)
    np.testing.assert_allclose(back.widths, [g.width for g in got])
    np.testing.assert_array_equal(back.object_ids, [g.detection for g in got])
    mesh = o3d.io.read_triangle_mesh(str(out / "scene0_scene.ply"))
    assert len(mesh.triangles) == 36 * len(got)


@pytest.mark.slow
def test_demo_saved_task_loads_with_its_store(demo_run):
    from vimex_jax.recognition.store import NegativeStore
    from vimex_jax.task import TaskDescription

    _, out, _, _ = demo_run
    task = TaskDescription.load(out / "task")
    assert task.object_names() == ["mug", "drill"]
    store = NegativeStore.open(out / "negatives.store")
    assert all(o.negatives.count == len(store) for o in task.objects.values())
    assert {p for o in task.objects.values() for p in o.parts} == {"body", "handle", "top"}


def test_demo_rejects_a_bad_scene_count(capsys):
    assert main(["demo", "--scenes", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["vimex demo: error: --scenes must be >= 1, got 0"]


def test_bench_lists_and_refuses_unknown_names(capsys, tmp_path, monkeypatch):
    assert main(["bench", "--list"]) == 0
    listed = capsys.readouterr().out
    assert "grasp_sim" in listed and "Grasp benchmark over procedural object families" in listed
    assert main(["bench", "no_such_bench"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no benchmark 'no_such_bench'" in err[0]
    (tmp_path / "echo.py").write_text('"""Exits with its argument."""\nimport sys\nsys.exit(int(sys.argv[1]))\n')
    monkeypatch.setenv("VIMEX_BENCHMARKS", str(tmp_path))
    assert main(["bench", "echo", "3"]) == 3
    monkeypatch.setenv("VIMEX_BENCHMARKS", str(tmp_path / "gone"))
    assert main(["bench", "--list"]) == 2
    assert "VIMEX_BENCHMARKS" in capsys.readouterr().err


@pytest.fixture(scope="module")
def grasp_sim():
    """benchmarks/grasp_sim.py loaded as a module, so its argument checks run in this process
    (one interpreter start instead of one per case); sys.path is left as it was."""
    import importlib.util
    import sys

    path = list(sys.path)
    try:
        spec = importlib.util.spec_from_file_location("grasp_sim_under_test", GRASP_SIM)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path[:] = path
    return module


@pytest.mark.parametrize("flag, option, message", [
    ("--classical", "no_such=1", "--classical names a field ClassicalConfig does not have"),
    ("--classical", "weight_lab=heavy", "--classical takes FIELD=VALUE with a ClassicalConfig number field"),
    ("--grasp", "part_radius", "--grasp takes PATH=VALUE with a number field of GraspConfig"),
    ("--grasp", "part_radius=-1", "--grasp: GraspConfig.part_radius must be >= 0, got -1.0"),
    ("--grasp", "mass_weight=1", "--grasp names 'mass_weight', not a number field of GraspConfig"),
    ("--classical", "clip=3", "--classical: classical featurizer: clip must be in (0, 1], got 3.0"),
    ("--engine", "shape.no_such=1", "--engine names 'shape.no_such', not a number field of EngineConfig"),
    ("--engine", "shape.part_weight=-1", "--engine: ShapeCompletion.part_weight must be >= 0, got -1.0"),
    ("--engine", "shape.part_weight=x", "--engine takes PATH=VALUE with a number field of EngineConfig"),
    ("--gripper", "robotiq", "--gripper: unknown gripper 'robotiq'"),
    ("--split", "test", "argument --split: invalid choice: 'test'"),
    ("--referee", "human", "argument --referee: invalid choice: 'human'"),
])
def test_grasp_benchmark_names_a_bad_override(grasp_sim, capsys, flag, option, message):
    """The overrides are read before anything is built, so a mistyped one fails in seconds."""
    with pytest.raises(SystemExit) as exited:
        grasp_sim.main([flag, option])
    assert exited.value.code == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]


def test_grasp_benchmark_script_exits_with_the_message():
    """Run as a script, a bad override ends the process with exit code 2 and its message."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, str(GRASP_SIM), "--grasp", "part_radius=-1"], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].endswith(
        "--grasp: GraspConfig.part_radius must be >= 0, got -1.0")


def test_grasp_benchmark_ceilings_take_the_heaviest_particle_of_each_kind():
    """``--ceilings``: with the referee's verdicts per particle, known geometry is the success of
    the heaviest antipodal and collision-free particle, known part that of the heaviest on-part
    one, any particle whether one succeeds; -inf particles are never judged."""
    from types import SimpleNamespace

    from vimex_jax.sim import verdicts

    # Particle i carries i in its pose; the verdicts are per particle, whatever the order asked.
    antipodal = np.array([1, 1, 0, 1, 1], bool)
    free = np.array([0, 1, 1, 1, 1], bool)
    on_part = np.array([1, 0, 1, 1, 1], bool)
    log_weight = np.array([-1.0, -2.0, -0.5, -3.0, -np.inf])  # heaviest first: 2, 0, 1, 3; 4 never
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.arange(5)
    asked = []

    def evaluate(p, w, target_object, target_part):
        i = p[:, 0, 3].astype(int)
        asked.append(i.tolist())
        ok = antipodal[i] & free[i] & on_part[i]
        return SimpleNamespace(antipodal=antipodal[i], collision_free=free[i], on_part=on_part[i], success=ok)

    referee = SimpleNamespace(evaluate=evaluate, gripper=SimpleNamespace(max_opening=0.08))
    case = SimpleNamespace(part_name="handle", target_object=0)
    grasps = SimpleNamespace(pose=poses, width=np.full(5, 0.03), log_weight=log_weight)
    det = SimpleNamespace(grasps={"handle": grasps})
    got = verdicts.ceiling_verdicts(referee, det, case)
    assert asked == [[2, 0, 1, 3]]
    # Heaviest sound particle: 1 (off part, fails); heaviest on part: 2 (not antipodal, fails);
    # 3 succeeds.
    assert got == dict(known_geometry=False, known_part=False, any_particle=True)
    on_part[1] = True  # now the heaviest sound particle succeeds
    assert verdicts.ceiling_verdicts(referee, det, case)["known_geometry"] is True
    antipodal[2] = free[2] = True  # and the heaviest on-part one
    assert verdicts.ceiling_verdicts(referee, det, case)["known_part"] is True
    assert verdicts.ceiling_verdicts(referee, None, case) == dict(known_geometry=False, known_part=False, any_particle=False)
    grasps.log_weight = np.full(5, -np.inf)
    assert verdicts.ceiling_verdicts(referee, det, case) == dict(known_geometry=False, known_part=False, any_particle=False)
