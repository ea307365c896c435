"""Saving and loading a task description (the directory layout is in :mod:`vimex_jax.task`).

The array names on disk are the flat keys of :func:`array_tree` (``objects.0.glb``,
``objects.0.shape.points``, ``objects.0.shape_descriptors``, ...); a scan's arrays keep the
names they have had since scans were first saved, so every task saved at this format version
loads, including those saved before a scan's descriptors, metadata or part labels were kept
(their manifest entries are absent and the scan loads without them) and before its grasp
candidates were (they are sampled on load, as ``set_shape`` samples them).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vimex_jax import storage
from vimex_jax.errors import FileFormatError, InputError, MismatchError
from vimex_jax.geometry.register import INSIDE_NODES, InsideGrid, ShapeModel, scan_inside_grid
from vimex_jax.grasp.carried import CarriedGrasps, antipodal_candidates
from vimex_jax.memory import Memory
from vimex_jax.scan import Scan
from vimex_jax.scribbles import Part
from vimex_jax.task.objects import NegativeRef, ObjectDescription, describe_identity, identity_diff

if TYPE_CHECKING:
    from vimex_jax.task.description import TaskDescription

FORMAT = "vimex-task"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
ARRAYS = "arrays"
_MANIFEST = storage.ManifestKind(file=MANIFEST, noun="task description", format_key="format", format=FORMAT,
                                 version_key="format_version", version=FORMAT_VERSION, version_error=MismatchError)


def array_tree(task: TaskDescription) -> dict[str, np.ndarray]:
    """Flat {key: array} of everything array-valued, keys like ``objects.0.parts.1.descriptors``."""
    flat: dict[str, np.ndarray] = {}
    for i, o in enumerate(task.objects.values()):
        pre = f"objects.{i}"
        flat[f"{pre}.glb"], flat[f"{pre}.spatial"] = o.glb, o.spatial
        flat[f"{pre}.neg_glb"], flat[f"{pre}.neg_spatial"] = o.neg_glb, o.neg_spatial
        for j, p in enumerate(o.parts.values()):
            flat[f"{pre}.parts.{j}.descriptors"], flat[f"{pre}.parts.{j}.mean"] = p.descriptors, p.mean
        if o.memory is not None:
            for field in Memory._fields:
                flat[f"{pre}.memory.{field}"] = np.asarray(getattr(o.memory, field))
        scan = o.scan
        if scan is not None:
            for field in ShapeModel._fields:
                flat[f"{pre}.shape.{field}"] = np.asarray(getattr(scan, field))
            if scan.descriptors is not None:
                flat[f"{pre}.shape_descriptors"], flat[f"{pre}.shape_seen"] = scan.descriptors, scan.seen
            if scan.metadata is not None:
                flat[f"{pre}.shape_metadata"] = scan.metadata
            if scan.parts:
                flat[f"{pre}.shape_part_prob"] = np.stack(list(scan.parts.values()))
            if scan.grasps is not None:
                for field in CarriedGrasps._fields:
                    flat[f"{pre}.shape_grasps.{field}"] = np.asarray(getattr(scan.grasps, field))
            if scan.inside is not None:
                for field in InsideGrid._fields:
                    flat[f"{pre}.shape_inside.{field}"] = np.asarray(getattr(scan.inside, field), np.float32)
    return {k: np.ascontiguousarray(v) for k, v in flat.items()}


def _scan_entry(scan: Scan | None) -> dict | None:
    if scan is None:
        return None
    return {"points": int(len(scan.valid)), "descriptors": scan.descriptors is not None,
            "metadata": scan.metadata is not None, "part_labels": None if scan.parts is None else list(scan.parts),
            "grasps": None if scan.grasps is None else int(len(scan.grasps.valid)),
            "inside": scan.inside is not None}


def manifest_of(task: TaskDescription, arrays: dict[str, np.ndarray]) -> dict:
    """The readable part of a saved task (everything but the arrays' bytes and checksums)."""
    objects = []
    for o in task.objects.values():
        objects.append({
            "name": o.name,
            "images": list(o.image_names),
            "negatives": dataclasses.asdict(o.negatives) if o.negatives is not None else None,
            "k": o.k,
            "k_curve": [list(x) for x in o.k_curve] if o.k_curve else None,
            "decisions": {str(i): d for i, d in sorted(o.decisions.items())},
            "added_negatives": list(o.negative_names),
            "parts": [{"name": p.name, "num_descriptors": int(len(p.descriptors)), "c_A": float(p.c_A)} for p in o.parts.values()],
            "memory": None if o.memory is None else {"records": int(len(o.memory.valid)), "metadata_dim": int(o.memory.metadata.shape[1])},
            "shape": _scan_entry(o.scan),
        })
    from vimex_jax import __version__

    return {
        "format": FORMAT,
        "format_version": task.format_version,
        "vimex_jax_version": __version__,
        "featurizer": task.featurizer,
        "descriptor_dim": task.dim,
        "num_patches": task.num_patches,
        "c_mean": task.c_mean,
        "objects": objects,
        "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)} for k, v in arrays.items()},
    }


def save(task: TaskDescription, path: str | Path) -> Path:
    """Write ``task`` atomically to the directory ``path``; returns it. Refuses (InputError) to
    replace a directory that is not a task description."""
    path = Path(path)
    if path.exists() and not (path / MANIFEST).is_file():
        raise InputError(f"{path} exists and is not a task description; refusing to replace it")
    with storage.atomic_directory(path) as tmp:
        flat = array_tree(task)
        stored = {k: v for k, v in flat.items() if v.size}  # orbax refuses zero-size arrays
        if stored:
            import orbax.checkpoint as ocp

            tree = {"/".join(k.split(".")): v for k, v in stored.items()}
            with ocp.StandardCheckpointer() as ckpt:
                ckpt.save((tmp / ARRAYS).resolve(), _nest(tree))
                ckpt.wait_until_finished()
        manifest = manifest_of(task, flat)
        manifest["files"] = {rel: v["sha256"] for rel, v in storage.files_table(tmp / ARRAYS, tmp).items()}
        storage.write_manifest(tmp / MANIFEST, manifest)
    return path


def _load_scan(mpath: Path, name: str, entry: dict, flat: dict[str, np.ndarray], pre: str) -> Scan:
    """An object's scan from its manifest entry; keys an older task lacks leave their parts out."""
    scan = Scan.of(ShapeModel(*(flat[f"{pre}.shape.{f}"] for f in ShapeModel._fields)))
    if entry.get("descriptors"):  # absent from tasks saved before they were kept
        scan = scan._replace(descriptors=flat[f"{pre}.shape_descriptors"], seen=flat[f"{pre}.shape_seen"].astype(bool))
    if entry.get("metadata"):  # absent from tasks saved before it was kept
        scan = scan._replace(metadata=flat[f"{pre}.shape_metadata"])
    labels = entry.get("part_labels")  # absent from tasks saved before they were kept
    if labels is not None:
        rows = flat[f"{pre}.shape_part_prob"] if labels else np.zeros((0, len(scan.valid)))
        if len(rows) != len(labels):
            raise FileFormatError(f"{mpath}: object {name!r} names {len(labels)} scan part "
                                  f"label row(s) but holds {len(rows)}")
        scan = scan._replace(parts={str(p): rows[j] for j, p in enumerate(labels)}, labelled=True)
    if entry.get("grasps"):
        grasps = CarriedGrasps(*(flat[f"{pre}.shape_grasps.{f}"] for f in CarriedGrasps._fields))
        if len(grasps.valid) != entry["grasps"]:
            raise FileFormatError(f"{mpath}: object {name!r} names {entry['grasps']} grasp candidate(s) "
                                  f"but holds {len(grasps.valid)}")
        scan = scan._replace(grasps=grasps._replace(valid=grasps.valid.astype(bool)))
    else:  # a task saved before scans kept their grasps: sample them as set_shape(_parts) would
        parts = None if not scan.parts else np.stack(list(scan.parts.values()))
        scan = scan._replace(grasps=antipodal_candidates(scan.points, scan.normals, scan.valid, part_prob=parts))
    if entry.get("inside"):
        inside = InsideGrid(*(flat[f"{pre}.shape_inside.{f}"] for f in InsideGrid._fields))
        if inside.origin.shape != (3,) or inside.spacing.shape != (3,) or inside.winding.shape != (INSIDE_NODES,) * 3:
            raise FileFormatError(f"{mpath}: object {name!r}: its scan's inside grid has shapes "
                                  f"{inside.origin.shape}, {inside.spacing.shape}, {inside.winding.shape}")
        scan = scan._replace(inside=inside)
    else:  # a task saved before scans kept it: compute it as set_shape would
        scan = scan._replace(inside=scan_inside_grid(scan.model))
    return scan


def load(cls: type[TaskDescription], path: str | Path, expect_featurizer: dict | None = None) -> TaskDescription:
    """Read a saved task as a ``cls`` (:meth:`TaskDescription.load
    <vimex_jax.task.TaskDescription.load>` says what is refused)."""
    path = storage.recover(Path(path), MANIFEST)
    mpath = path / MANIFEST
    manifest = storage.read_manifest(path, _MANIFEST)
    saved = manifest["featurizer"]
    if expect_featurizer is not None:
        if int(saved.get("dim", -1)) != int(expect_featurizer.get("dim", -2)):
            raise MismatchError(
                f"{path}: descriptor size {saved.get('dim')} (featurizer {describe_identity(saved)}) but the "
                f"current featurizer {describe_identity(expect_featurizer)} gives {expect_featurizer.get('dim')}"
            )
        diff = identity_diff(saved, expect_featurizer)
        if diff:
            raise MismatchError(
                f"{path}: built with featurizer {describe_identity(saved)}, current is "
                f"{describe_identity(expect_featurizer)} ({diff})"
            )
    flat = _read_arrays(path, manifest)
    try:
        task = cls(saved, c_mean=float(manifest["c_mean"]))
        for i, om in enumerate(manifest["objects"]):
            pre = f"objects.{i}"
            neg = om["negatives"]
            obj = ObjectDescription(
                name=om["name"], image_names=list(om["images"]),
                glb=flat[f"{pre}.glb"], spatial=flat[f"{pre}.spatial"],
                negatives=NegativeRef(neg["path"], dict(neg["featurizer"]), int(neg["count"])) if neg else None,
                k=int(om["k"]), k_curve=[(int(a), float(b)) for a, b in om["k_curve"]] if om["k_curve"] else None,
                decisions={int(i): str(d) for i, d in om["decisions"].items()},
                negative_names=list(om["added_negatives"]),
                neg_glb=flat[f"{pre}.neg_glb"], neg_spatial=flat[f"{pre}.neg_spatial"],
            )
            for j, pm in enumerate(om["parts"]):
                obj.parts[pm["name"]] = Part(pm["name"], flat[f"{pre}.parts.{j}.descriptors"],
                                             flat[f"{pre}.parts.{j}.mean"], float(pm["c_A"]))
            if om["memory"] is not None:
                obj.memory = Memory(*(flat[f"{pre}.memory.{f}"] for f in Memory._fields))
            if om.get("shape") is not None:  # absent from tasks saved before scans were kept
                obj.scan = _load_scan(mpath, obj.name, om["shape"], flat, pre)
            task.objects[obj.name] = obj
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(f"{mpath}: incomplete task manifest ({type(err).__name__}: {err})") from None
    return task


def _nest(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for key, v in flat.items():
        node = tree
        *head, last = key.split("/")
        for h in head:
            node = node.setdefault(h, {})
        node[last] = v
    return tree


def _flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        out.update(_flatten(v, key) if isinstance(v, dict) else {key: v})
    return out


def _read_arrays(path: Path, manifest: dict) -> dict[str, np.ndarray]:
    try:
        specs = {k: (tuple(s["shape"]), np.dtype(s["dtype"])) for k, s in manifest["arrays"].items()}
        files = dict(manifest["files"])
    except (KeyError, TypeError, AttributeError) as err:
        raise FileFormatError(f"{path / MANIFEST}: incomplete task manifest ({err})") from None
    storage.check_files(path, {rel: (None, digest) for rel, digest in files.items()}, "task description")
    stored = {k for k, (shape, _) in specs.items() if int(np.prod(shape))}
    flat: dict[str, np.ndarray] = {}
    if stored:
        import orbax.checkpoint as ocp

        try:
            with ocp.StandardCheckpointer() as ckpt:
                flat = {k: np.asarray(v) for k, v in _flatten(ckpt.restore((path / ARRAYS).resolve())).items()}
        except Exception as err:  # orbax/tensorstore raise many types for a damaged checkpoint
            raise FileFormatError(f"{path / ARRAYS}: unreadable array checkpoint ({type(err).__name__}: {err})") from None
    for key, (shape, dtype) in specs.items():
        if key not in stored:
            flat[key] = np.zeros(shape, dtype)
        elif key not in flat or flat[key].shape != shape or flat[key].dtype != dtype:
            got = flat[key].shape if key in flat else "missing"
            raise FileFormatError(f"{path / ARRAYS}: array {key} is {got}, the manifest says {shape} {dtype}")
    return flat
