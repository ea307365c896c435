"""TaskDescription: editing, the engine's padded arrays, atomic saving, refusal of mismatches."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from vimex_jax import storage
from vimex_jax import task as task_mod
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.geometry.register import ShapeModel
from vimex_jax.memory import Memory, VertexDescriptors
from vimex_jax.scan import Scan
from vimex_jax.scribbles import Part
from vimex_jax.task import NegativeRef, TaskCapacity, TaskDescription

IDENT = {"name": "fake-v1", "dim": 8, "patch_size": 14, "stride": 14, "image_size": 28, "grid": [2, 2]}
ROOT = Path(__file__).resolve().parents[1]


def write_older_manifest(task_dir, manifest):
    """Rewrite a task's manifest as an older vimex_jax wrote it: without its own checksum."""
    manifest = {k: v for k, v in manifest.items() if k != storage.SELF_HASH_KEY}
    (task_dir / "manifest.json").write_text(json.dumps(manifest))


def descs(rng, n, d=8, p=4):
    return rng.normal(size=(n, d)).astype(np.float32), rng.normal(size=(n, p, d)).astype(np.float32)


def build(seed=0):
    rng = np.random.default_rng(seed)
    t = TaskDescription(IDENT, c_mean=0.123456789)
    t.add_object("cup", NegativeRef("/stores/neg", dict(IDENT), 1000), k=3)
    g, s = descs(rng, 3)
    t.add_positive("cup", g, s, ["a.png", "b.png", "c.png"])
    g1, s1 = descs(rng, 1)
    t.add_positive("cup", g1[0], s1[0].reshape(2, 2, 8), "d.png")  # one exemplar, (h, w, D) grid
    t.set_k("cup", 4, [(1, 0.5), (4, 0.9)])
    t.set_decision("cup", 17, "keep")
    t.set_decision("cup", 42, "remove")
    gn, sn = descs(rng, 2)
    t.add_negative("cup", gn, sn, ["other_cup1.png", "other_cup2.png"])
    t.add_part("cup", Part("handle", rng.normal(size=(5, 8)).astype(np.float32), rng.normal(size=8).astype(np.float32), 0.25))
    t.add_part("cup", Part("rim", rng.normal(size=(2, 8)).astype(np.float32), rng.normal(size=8).astype(np.float32), -0.125))
    t.set_memory("cup", Memory(rng.normal(size=(6, 8)).astype(np.float32), rng.uniform(size=(6, 1)).astype(np.float32),
                               np.array([1, 1, 1, 0, 1, 1], bool)))
    normals = rng.normal(size=(5, 3)).astype(np.float32)
    t.set_shape("cup", ShapeModel(rng.normal(size=(5, 3)).astype(np.float32), normals / np.linalg.norm(normals, axis=1, keepdims=True),
                                  np.full(5, 1e-3, np.float32), np.array([1, 1, 1, 1, 0], bool)),
                VertexDescriptors(rng.normal(size=(5, 8)).astype(np.float32), np.array([1, 0, 1, 1, 1], bool),
                                  np.zeros(5, np.int32)))
    t.add_object("pan")  # no store, no parts, no memory: empty arrays must survive a save
    t.add_positive("pan", *descs(rng, 1), ["p.png"])
    return t


def assert_same(a: TaskDescription, b: TaskDescription):
    assert a.featurizer == b.featurizer and a.c_mean == b.c_mean and a.format_version == b.format_version
    assert list(a.objects) == list(b.objects)
    for oa, ob in zip(a.objects.values(), b.objects.values()):
        assert oa.image_names == ob.image_names and oa.k == ob.k and oa.k_curve == ob.k_curve
        assert oa.decisions == ob.decisions and oa.negatives == ob.negatives
        assert oa.negative_names == ob.negative_names
        for f in ("glb", "spatial", "neg_glb", "neg_spatial"):
            np.testing.assert_array_equal(getattr(oa, f), getattr(ob, f))
        assert list(oa.parts) == list(ob.parts)
        for pa, pb in zip(oa.parts.values(), ob.parts.values()):
            assert pa.name == pb.name and pa.c_A == pb.c_A
            np.testing.assert_array_equal(pa.descriptors, pb.descriptors)
            np.testing.assert_array_equal(pa.mean, pb.mean)
        assert (oa.memory is None) == (ob.memory is None)
        if oa.memory is not None:
            for x, y in zip(oa.memory, ob.memory):
                np.testing.assert_array_equal(x, y)
        assert (oa.scan is None) == (ob.scan is None)
        if oa.scan is not None:
            chex.assert_trees_all_equal(oa.scan.model, ob.scan.model)
            for f in ("descriptors", "seen", "metadata"):
                assert (getattr(oa.scan, f) is None) == (getattr(ob.scan, f) is None)
                if getattr(oa.scan, f) is not None:
                    np.testing.assert_array_equal(getattr(oa.scan, f), getattr(ob.scan, f))
            assert (oa.scan.parts is None) == (ob.scan.parts is None) and oa.scan.labelled == ob.scan.labelled
            if oa.scan.parts is not None:
                assert list(oa.scan.parts) == list(ob.scan.parts)
                for part, row in oa.scan.parts.items():
                    np.testing.assert_array_equal(row, ob.scan.parts[part])
    chex.assert_trees_all_equal(a.arrays(), b.arrays())


def test_arrays_are_the_padded_state():
    t = build()
    cup = t.objects["cup"]
    arr = t.arrays()
    assert arr.object_valid.tolist() == [True, True]
    assert arr.k.tolist() == [4, 5]
    np.testing.assert_array_equal(arr.pos_glb[0], cup.glb)
    np.testing.assert_array_equal(arr.pos_valid, [[True] * 4, [True, False, False, False]])
    np.testing.assert_array_equal(arr.pos_glb[1, 1:], 0.0)
    np.testing.assert_array_equal(arr.pos_spatial[0, 3], cup.spatial[3])
    np.testing.assert_array_equal(arr.excluded[0, :1], [42])
    np.testing.assert_array_equal(arr.excluded_valid, [[True], [False]])
    np.testing.assert_array_equal(arr.neg_valid, [[True, True], [False, False]])
    np.testing.assert_array_equal(arr.parts.means[0], np.stack([p.mean for p in cup.parts.values()]))
    np.testing.assert_array_equal(arr.parts.c_A[0], [0.25, -0.125])
    np.testing.assert_array_equal(arr.parts.valid, [[True, True], [False, False]])
    np.testing.assert_array_equal(arr.memory.valid[0], cup.memory.valid)
    np.testing.assert_array_equal(arr.memory.valid[1], False)
    assert arr.c_mean == np.float32(0.123456789)


def test_decisions_take_effect_at_once():
    t = build()
    rng = np.random.default_rng(5)
    g, s = descs(rng, 1)
    t.set_decision("cup", 7, "positive", glb=g, spatial=s)
    arr = t.arrays()
    assert arr.pos_valid[0].sum() == 5
    np.testing.assert_array_equal(arr.pos_glb[0, 4], g[0])
    assert t.objects["cup"].image_names[-1] == "store:7"
    assert sorted(arr.excluded[0][arr.excluded_valid[0]].tolist()) == [7, 42]
    t.set_decision("cup", 7, "keep")  # changed their mind: back among the negatives
    arr = t.arrays()
    assert arr.pos_valid[0].sum() == 4 and "store:7" not in t.objects["cup"].image_names
    assert arr.excluded[0][arr.excluded_valid[0]].tolist() == [42]
    with pytest.raises(InputError, match="needs its descriptors"):
        t.set_decision("cup", 8, "positive")
    with pytest.raises(InputError, match="one of keep, positive, remove"):
        t.set_decision("cup", 8, "maybe")
    with pytest.raises(InputError, match="outside the store"):
        t.set_decision("cup", 1000, "remove")


def test_part_edits_keep_order():
    t = build()
    t.rename_part("cup", "handle", "grip")
    assert list(t.objects["cup"].parts) == ["grip", "rim"]
    assert t.objects["cup"].parts["grip"].name == "grip"
    with pytest.raises(InputError, match="already has a part 'rim'"):
        t.rename_part("cup", "grip", "rim")
    t.remove_part("cup", "rim")
    np.testing.assert_array_equal(t.arrays().parts.c_A[0], [0.25])
    with pytest.raises(InputError, match="no part 'rim'"):
        t.remove_part("cup", "rim")


def test_input_checks_name_the_object():
    t = build()
    with pytest.raises(InputError, match="'cup'.*descriptor size 5"):
        t.add_positive("cup", np.zeros((1, 5)), np.zeros((1, 4, 5)), ["x.png"])
    with pytest.raises(InputError, match="'cup'.*3 spatial descriptors per image.*4"):
        t.add_positive("cup", np.zeros((1, 8)), np.zeros((1, 3, 8)), ["x.png"])
    with pytest.raises(InputError, match="no object 'mug'"):
        t.add_part("mug", Part("x", np.zeros((1, 8)), np.zeros(8), 0.0))
    with pytest.raises(MismatchError, match="negative store /s.*stride: 7 vs 14"):
        t.add_object("bowl", NegativeRef("/s", {**IDENT, "stride": 7}, 5))


def test_scanned_shapes_are_checked_padded_and_optional(tmp_path):
    t = build()
    a = t.arrays(TaskCapacity(shape=8))
    assert a.scan.points.shape == (2, 8, 3) and a.scan.areas.shape == (2, 8)
    np.testing.assert_array_equal(a.scan.valid, [[1, 1, 1, 1, 0, 0, 0, 0], [0] * 8])  # the pan has no scan
    np.testing.assert_array_equal(a.scan.points[0, :5], t.objects["cup"].scan.points)
    with pytest.raises(InputError, match="needs 5 shape but the capacity is 4"):
        t.arrays(TaskCapacity(shape=4))
    good = t.objects["cup"].scan.model
    for bad, match in (
        (good._replace(points=good.points[:, :2]), "'cup' shape: points"),
        (good._replace(areas=good.areas[:3]), "'cup' shape: points"),
        (good._replace(normals=2 * good.normals), "unit length"),
        (good._replace(areas=-good.areas), "positive"),
        (good._replace(points=np.full_like(good.points, np.nan)), "finite"),
    ):
        with pytest.raises(InputError, match=match):
            t.set_shape("cup", bad)
    assert "scanned shape: 4 surface point(s), 4 with descriptors" in t.summary()
    # The samples' descriptors: padded with the points, zero where no photo saw the sample.
    cup = t.objects["cup"]
    np.testing.assert_array_equal(a.scan.seen, [[1, 0, 1, 1, 1, 0, 0, 0], [0] * 8])
    assert a.scan.descriptors.shape == (2, 8, 8) and not a.scan.descriptors[0, 1].any()
    np.testing.assert_array_equal(a.scan.descriptors[0, [0, 2, 3, 4]], cup.scan.descriptors[[0, 2, 3, 4]])
    plain = cup.scan.descriptors + 1.0
    t.set_shape("cup", good, plain)  # a plain (S, D) array: every sample seen
    assert t.objects["cup"].scan.seen.all() and np.array_equal(t.objects["cup"].scan.descriptors, plain)
    for bad in (plain[:4], plain[:, :7], np.full_like(plain, np.inf), "not an array"):
        with pytest.raises(InputError, match="'cup' shape descriptors"):
            t.set_shape("cup", good, bad)
    assert np.array_equal(t.objects["cup"].scan.descriptors, plain)  # a refused call changes nothing
    t.set_shape("cup", good)  # a new scan without descriptors drops the old ones
    assert t.objects["cup"].scan.descriptors is None and not t.arrays().scan.seen.any()
    t.set_shape("cup", good, plain)
    # A task saved before scans were kept (no "shape" in its manifest) loads without one, and
    # one saved before their descriptors were kept loads the scan alone.
    t.save(tmp_path / "cup.task")
    manifest = json.loads((tmp_path / "cup.task" / "manifest.json").read_text())
    assert manifest["objects"][0]["shape"] == {"points": 5, "descriptors": True, "metadata": False,
                                                  "part_labels": None, "grasps": 0, "inside": True}
    assert manifest["objects"][1]["shape"] is None
    del manifest["objects"][0]["shape"]["descriptors"]
    write_older_manifest(tmp_path / "cup.task", manifest)
    older = TaskDescription.load(tmp_path / "cup.task").objects["cup"]
    assert older.scan is not None and older.scan.descriptors is None and older.scan.seen is None
    for o in manifest["objects"]:
        del o["shape"]
    write_older_manifest(tmp_path / "cup.task", manifest)
    assert TaskDescription.load(tmp_path / "cup.task").objects["cup"].scan is None
    t.set_shape("cup", None)
    assert t.objects["cup"].scan is None


def test_a_scans_own_metadata_is_checked_padded_and_saved(tmp_path):
    t = build()
    cup = t.objects["cup"]
    meta = np.array([[0.03], [0.0], [0.05], [0.01], [0.02]], np.float32)  # sample 1 has no distance
    t.set_shape("cup", cup.scan.model, cup.scan.descriptors, meta)
    a = t.arrays(TaskCapacity(shape=8))
    assert a.scan.metadata.shape == (2, 8, 1)
    np.testing.assert_array_equal(a.scan.metadata[0, :5], meta)
    assert not a.scan.metadata[0, 5:].any() and not a.scan.metadata[1].any()  # padding; the pan has no scan
    assert "4 with metadata" in t.summary()
    t.save(tmp_path / "cup.task")
    back = TaskDescription.load(tmp_path / "cup.task")
    assert_same(t, back)
    np.testing.assert_array_equal(back.objects["cup"].scan.metadata, meta)
    for bad, match in (
        (meta[:4], r"\(5, R\) expected"),
        (meta[:, 0], r"\(5, R\) expected"),
        (np.full_like(meta, np.nan), "finite"),
        (-meta, ">= 0"),
        ("rows", "float array"),
    ):
        with pytest.raises(InputError, match=match):
            t.set_shape("cup", cup.scan.model, cup.scan.descriptors, bad)
    np.testing.assert_array_equal(t.objects["cup"].scan.metadata, meta)  # a refused call changes nothing
    # Rows of another width than the memory's records cannot share the engine's metadata axis.
    t.set_shape("cup", cup.scan.model, None, np.zeros((5, 3), np.float32))
    with pytest.raises(InputError, match="scan's metadata has 3 value"):
        t.arrays()
    t.set_shape("cup", cup.scan.model)  # a new scan without metadata drops the old rows
    assert t.objects["cup"].scan.metadata is None and not t.arrays().scan.metadata.any()
    # A task saved before the scan's metadata was kept loads without it.
    manifest = json.loads((tmp_path / "cup.task" / "manifest.json").read_text())
    assert manifest["objects"][0]["shape"]["metadata"] is True
    del manifest["objects"][0]["shape"]["metadata"]
    write_older_manifest(tmp_path / "cup.task", manifest)
    older = TaskDescription.load(tmp_path / "cup.task").objects["cup"]
    assert older.scan is not None and older.scan.descriptors is not None and older.scan.metadata is None


def test_a_scans_part_labels_are_checked_padded_saved_and_follow_the_parts(tmp_path):
    t = build()
    cup = t.objects["cup"]
    handle = np.array([0.9, 0.1, 0.0, 0.5, 0.2], np.float32)
    rim = np.array([0.05, 0.8, 0.0, 0.5, 0.3], np.float32)  # sample 2 is none of the parts
    with pytest.raises(InputError, match="call set_shape before"):
        t.set_shape_parts("pan", {})
    for bad, match in (
        ({"handle": handle}, r"missing \['rim'\]"),
        ({"handle": handle, "rim": rim, "lid": rim}, r"unknown \['lid'\]"),
        ({"handle": handle, "rim": rim[:4]}, r"\(5,\) expected"),
        ({"handle": handle, "rim": rim - 0.1}, r"probabilities in \[0, 1\]"),
        ({"handle": handle, "rim": np.full(5, np.nan)}, r"probabilities in \[0, 1\]"),
        ({"handle": handle, "rim": np.full(5, 0.5, np.float32)}, r"sum to 1.4000 > 1 over the parts at sample 0"),
        ([handle, rim], "must be a dict"),
    ):
        with pytest.raises(InputError, match=match):
            t.set_shape_parts("cup", bad)
    assert t.objects["cup"].scan.parts is None and not t.objects["cup"].scan.labelled  # refused calls change nothing
    t.set_shape_parts("cup", {"rim": rim, "handle": handle})
    assert t.objects["cup"].scan.labelled and list(t.objects["cup"].scan.parts) == ["rim", "handle"]
    a = t.arrays(TaskCapacity(shape=8, parts=3))
    assert a.scan.parts.shape == (2, 3, 8) and a.scan.labelled.tolist() == [True, False]
    np.testing.assert_array_equal(a.scan.parts[0, :2, :5], np.stack([handle, rim]))  # the parts' order
    assert not a.scan.parts[0, 2:].any() and not a.scan.parts[0, :, 5:].any() and not a.scan.parts[1].any()
    assert "scan part labels (mean p): rim 0.33, handle 0.34" in t.summary()
    t.save(tmp_path / "cup.task")
    back = TaskDescription.load(tmp_path / "cup.task")
    assert_same(t, back)
    # Renaming and removing a part carry its row along; a part added later needs labels again.
    t.rename_part("cup", "rim", "lip")
    np.testing.assert_array_equal(t.arrays().scan.parts[0, 1], rim)
    t.remove_part("cup", "handle")
    np.testing.assert_array_equal(t.arrays().scan.parts[0, 0], rim)
    assert list(t.objects["cup"].scan.parts) == ["lip"]
    t.add_part("cup", back.objects["cup"].parts["handle"])
    with pytest.raises(InputError, match="no row for part 'handle'"):
        t.arrays()
    t.set_shape("cup", cup.scan.model, cup.scan.descriptors)  # a new scan drops the old labels
    assert t.objects["cup"].scan.parts is None and not t.arrays().scan.labelled.any()
    t.set_shape_parts("cup", {"lip": rim, "handle": handle})
    t.set_shape_parts("cup", None)  # None removes the labels, not the scan
    assert t.objects["cup"].scan.parts is None and t.objects["cup"].scan.descriptors is not None
    # A task saved before the labels were kept loads without them.
    manifest = json.loads((tmp_path / "cup.task" / "manifest.json").read_text())
    assert manifest["objects"][0]["shape"]["part_labels"] == ["rim", "handle"]
    del manifest["objects"][0]["shape"]["part_labels"]
    write_older_manifest(tmp_path / "cup.task", manifest)
    assert TaskDescription.load(tmp_path / "cup.task").objects["cup"].scan.parts is None


def test_the_scan_travels_as_one_pytree_of_fixed_structure():
    # With a fixed capacity, a scan with or without descriptors, metadata and labels (and an
    # object without one) gives the engine the same tree: one compiled engine takes them all.
    t = build()
    cap = TaskCapacity(objects=3, positives=8, negatives=4, excluded=4, parts=4, memory=8, metadata_dim=1, shape=8)
    plain = build()
    plain.set_shape("cup", plain.objects["cup"].scan.model)
    full = build()
    full.set_shape("cup", full.objects["cup"].scan.model, full.objects["cup"].scan.descriptors, np.ones((5, 1), np.float32))
    full.set_shape_parts("cup", {"handle": np.full(5, 0.5, np.float32), "rim": np.full(5, 0.25, np.float32)})
    unscanned = build()
    unscanned.set_shape("cup", None)

    def spec(arr):
        return jax.tree.map(lambda x: (np.shape(x), np.asarray(x).dtype), arr)

    want = spec(t.arrays(cap))
    for other in (plain, full, unscanned):
        assert spec(other.arrays(cap)) == want
    scan = full.arrays(cap).scan
    assert isinstance(scan, Scan) and scan.parts.shape == (3, 4, 8) and scan.labelled.tolist() == [True, False, False]
    # .model is the surface alone, the ShapeModel that geometry.register takes, batched here.
    model = scan.model
    assert isinstance(model, ShapeModel)
    for f in ShapeModel._fields:
        np.testing.assert_array_equal(getattr(model, f), getattr(scan, f))
    # Under jit the whole scan is one argument; slicing an object out keeps its fields.
    one = jax.jit(lambda s, o: jax.tree.map(lambda x: x[o], s))(scan, 0)
    np.testing.assert_array_equal(one.parts[:2, :5], [np.full(5, 0.5), np.full(5, 0.25)])
    np.testing.assert_array_equal(one.metadata[:5], 1.0)
    assert bool(one.labelled)


def test_a_task_saved_in_the_layout_before_the_scan_pytree_loads_equal(tmp_path):
    # The scan's arrays and manifest entry on disk are those of format version 1; a task written
    # in that layout (here: by hand, from the arrays' old names) loads as the same task.
    t = build()
    cup = t.objects["cup"]
    t.set_shape("cup", cup.scan.model, cup.scan.descriptors, np.full((5, 1), 0.02, np.float32))
    t.set_shape_parts("cup", {"handle": np.full(5, 0.5, np.float32), "rim": np.full(5, 0.25, np.float32)})
    out = t.save(tmp_path / "cup.task")
    manifest = json.loads((out / "manifest.json").read_text())
    scan_keys = {k for k in manifest["arrays"] if k.startswith("objects.0.shape")}
    assert scan_keys == {"objects.0.shape.points", "objects.0.shape.normals", "objects.0.shape.areas",
                         "objects.0.shape.valid", "objects.0.shape_descriptors", "objects.0.shape_seen",
                         "objects.0.shape_metadata", "objects.0.shape_part_prob"} | {
                         f"objects.0.shape_grasps.{f}" for f in ("contacts", "approach", "valid")} | {
                         f"objects.0.shape_inside.{f}" for f in ("origin", "spacing", "winding")}
    assert manifest["objects"][0]["shape"] == {"points": 5, "descriptors": True, "metadata": True,
                                                  "part_labels": ["handle", "rim"], "grasps": 0, "inside": True}
    assert manifest["format_version"] == 1
    del manifest["objects"][0]["shape"]["grasps"]  # candidates came later: they are sampled on load
    del manifest["objects"][0]["shape"]["inside"]  # and so is the inside grid, computed on load
    manifest["arrays"] = {k: v for k, v in manifest["arrays"].items() if not k.startswith("objects.0.shape_inside")}
    # Rewrite the arrays from the old layout's names alone: the loader reads nothing else.
    old = {
        "objects.0.shape.points": np.asarray(cup.scan.points), "objects.0.shape.normals": np.asarray(cup.scan.normals),
        "objects.0.shape.areas": np.asarray(cup.scan.areas), "objects.0.shape.valid": np.asarray(cup.scan.valid),
        "objects.0.shape_descriptors": cup.scan.descriptors, "objects.0.shape_seen": cup.scan.seen,
        "objects.0.shape_metadata": cup.scan.metadata,
        "objects.0.shape_part_prob": np.stack([cup.scan.parts["handle"], cup.scan.parts["rim"]]),
    }
    flat = {k: v for k, v in task_mod.persist.array_tree(t).items()
            if k not in old and not k.startswith("objects.0.shape_inside")} | old
    shutil.rmtree(out / "arrays")
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save((out / "arrays").resolve(), task_mod.persist._nest({k.replace(".", "/"): np.ascontiguousarray(v)
                                                                     for k, v in flat.items() if v.size}))
        ckpt.wait_until_finished()
    manifest["files"] = {rel: v["sha256"] for rel, v in storage.files_table(out / "arrays", out).items()}
    storage.write_manifest(out / "manifest.json", {k: v for k, v in manifest.items() if k != storage.SELF_HASH_KEY})
    back = TaskDescription.load(out)
    assert_same(t, back)
    assert back.objects["cup"].scan.labelled and back.objects["pan"].scan is None


def test_capacity_fixes_shapes_and_the_engine_does_not_retrace():
    cap = TaskCapacity(objects=3, positives=8, negatives=4, excluded=4, parts=4, memory=8, metadata_dim=1)
    a, b = build(0).arrays(cap), build(1).arrays(cap)
    assert a.pos_spatial.shape == (3, 8, 4, 8) and a.memory.metadata.shape == (3, 8, 1)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def mean_positive(arr):
        w = arr.pos_valid[..., None]
        return jnp.sum(arr.pos_glb * w, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1)

    for arr, t in ((a, build(0)), (b, build(1))):
        got = mean_positive(arr)
        np.testing.assert_allclose(got[0], t.objects["cup"].glb.mean(0), rtol=1e-5, atol=1e-6)
    with pytest.raises(InputError, match="needs 4 positives but the capacity is 2"):
        build().arrays(TaskCapacity(positives=2))


def test_save_load_round_trip_and_replace(tmp_path):
    t = build()
    out = tmp_path / "cup.task"
    t.save(out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["format_version"] == task_mod.FORMAT_VERSION and manifest["featurizer"] == IDENT
    assert manifest["arrays"]["objects.0.spatial"]["shape"] == [4, 4, 8]
    assert manifest["files"] and all(len(h) == 64 for h in manifest["files"].values())
    assert_same(t, TaskDescription.load(out, expect_featurizer=IDENT))
    t.remove_part("cup", "rim")
    t.save(out)
    assert_same(t, TaskDescription.load(out))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cup.task"]  # no temp or aside left


@pytest.mark.parametrize("change, message", [
    ({"dim": 16}, r"descriptor size 8 .* gives 16"),
    ({"stride": 7}, r"stride: 14 vs 7"),
    ({"name": "dinov2_vits14"}, r"name: 'fake-v1' vs 'dinov2_vits14'"),
])
def test_load_refuses_another_featurizer(tmp_path, change, message):
    build().save(tmp_path / "t")
    with pytest.raises(MismatchError, match=message):
        TaskDescription.load(tmp_path / "t", expect_featurizer={**IDENT, **change})


def test_load_refuses_another_format_version(tmp_path):
    build().save(tmp_path / "t")
    m = tmp_path / "t" / "manifest.json"
    doc = json.loads(m.read_text())
    doc["format_version"] = 99
    m.write_text(json.dumps(doc))
    with pytest.raises(MismatchError, match="format version 99"):
        TaskDescription.load(tmp_path / "t")


def test_corrupt_or_truncated_files_are_named(tmp_path):
    build().save(tmp_path / "t")
    files = json.loads((tmp_path / "t" / "manifest.json").read_text())["files"]
    victim = max(files, key=lambda f: (tmp_path / "t" / f).stat().st_size)
    p = tmp_path / "t" / victim
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(FileFormatError, match=str(p)):
        TaskDescription.load(tmp_path / "t")
    (tmp_path / "t" / "manifest.json").write_text('{"format": "vimex-task", "format_')
    with pytest.raises(FileFormatError, match="manifest.json"):
        TaskDescription.load(tmp_path / "t")
    with pytest.raises(FileFormatError, match="no such task"):
        TaskDescription.load(tmp_path / "missing")
    (tmp_path / "junk").mkdir()
    with pytest.raises(InputError, match="not a task description; refusing"):
        build().save(tmp_path / "junk")


CRASH_SCRIPT = """
import sys
from vimex_jax import task
t = task.TaskDescription.load(sys.argv[1])
t.remove_part("cup", "rim")
t.set_k("cup", 9)
t.save(sys.argv[1])
print("save finished", flush=True)
"""


# Every stage of the atomic write is crash-tested in test_storage.py; here the payload stage
# runs by default and the other two with -m slow (each is a fresh process).
@pytest.mark.parametrize("stage", ["payload", pytest.param("staged", marks=pytest.mark.slow),
                                   pytest.param("aside", marks=pytest.mark.slow)])
def test_crash_mid_save_leaves_the_previous_version(tmp_path, crash_at, stage):
    v1 = build()
    out = tmp_path / "cup.task"
    v1.save(out)
    proc = crash_at(CRASH_SCRIPT, stage, out)
    assert proc.returncode == crash_at.exit_code, proc.stderr
    assert "save finished" not in proc.stdout
    assert_same(v1, TaskDescription.load(out))
    # The next save cleans up what the crash left behind.
    v1.save(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cup.task"]


@pytest.mark.slow
def test_sigkill_at_random_moments_never_loses_the_task(tmp_path):
    v1 = build()
    out = tmp_path / "cup.task"
    v1.save(out)
    script = textwrap.dedent("""
        import sys
        from vimex_jax import task
        t = task.TaskDescription.load(sys.argv[1])
        print("ready", flush=True)
        while True:
            t.set_k("cup", 9 if t.objects["cup"].k != 9 else 4)
            t.save(sys.argv[1])
    """)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    rng = np.random.default_rng(0)
    for _ in range(4):
        proc = subprocess.Popen([sys.executable, "-c", script, str(out)], env=env, stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        try:
            proc.wait(timeout=float(rng.uniform(0.2, 1.5)))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        got = TaskDescription.load(out)
        assert got.objects["cup"].k in (4, 9)
        v1.set_k("cup", got.objects["cup"].k, v1.objects["cup"].k_curve if got.objects["cup"].k_curve else None)
        assert_same(v1, got)
