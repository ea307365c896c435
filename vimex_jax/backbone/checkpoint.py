"""Converted DINOv2 parameters on disk: an orbax checkpoint plus a JSON of what it is.

A weights directory holds::

    DIR/vimex_weights.json   format version, variant, model config, source file name and
                             sha256, position-embedding interpolation policy, and the size and
                             sha256 of every file under params/
    DIR/params/              orbax StandardCheckpointer tree of the converted parameters

It is written into a temporary sibling directory and renamed into place, so a crash leaves
either the old directory or the new one, never half of one. Loading checks the format version,
every file's size and (by default) sha256, and the restored tree against the model's own
parameter shapes; any damage raises :class:`~vimex_jax.errors.FileFormatError` naming the file.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import importlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

from vimex_jax.errors import FileFormatError, InputError

FORMAT_VERSION = 1
METADATA_FILE = "vimex_weights.json"
PARAMS_DIR = "params"
KIND = "vimex_jax.dinov2_params"


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _files_table(root: Path) -> dict[str, dict]:
    table = {}
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        table[f.relative_to(root).as_posix()] = {"size": f.stat().st_size, "sha256": sha256_file(f)}
    return table


def _plain(value: Any) -> Any:
    """JSON-ready form of a config field (enums by value, tuples as lists)."""
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    return value


def _config_to_json(config: Any) -> dict:
    if not dataclasses.is_dataclass(config):
        raise InputError(f"config must be a dataclass (e.g. dinov2.DinoV2Config), got {type(config).__name__}")
    return {f.name: _plain(getattr(config, f.name)) for f in dataclasses.fields(config)}


def _config_from_json(class_path: str, fields: dict, where: Path) -> Any:
    module_name, _, qualname = class_path.rpartition(".")
    if not module_name.startswith("vimex_jax."):
        raise FileFormatError(f"{where}: config class {class_path!r} is not a vimex_jax class")
    try:
        cls = getattr(importlib.import_module(module_name), qualname)
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
        return cls(**kwargs)
    except (ImportError, AttributeError, TypeError) as err:
        raise FileFormatError(f"{where}: cannot rebuild the model config {class_path} ({err})") from None


def save_params(
    directory: str | os.PathLike,
    config: Any,
    params: Any,
    source_path: str | os.PathLike | None = None,
) -> Path:
    """Write ``params`` (a pytree of arrays) of model ``config`` to ``directory``, atomically.

    ``source_path``: the raw checkpoint they were converted from; its name and sha256 go into
    the metadata so a user can tell where weights came from. An existing ``directory`` is
    replaced only once the new one is complete. Returns the directory.
    """
    import orbax.checkpoint as ocp

    target = Path(directory).expanduser().absolute()
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp / PARAMS_DIR, params)
            ckpt.wait_until_finished()
        source = None
        if source_path is not None:
            src = Path(source_path)
            source = {"name": src.name, "sha256": sha256_file(src), "size": src.stat().st_size}
        variant = getattr(config, "variant", None)
        meta = {
            "kind": KIND,
            "format_version": FORMAT_VERSION,
            "variant": variant,
            "config_class": f"{type(config).__module__}.{type(config).__qualname__}",
            "config": _config_to_json(config),
            "interpolation": _plain(getattr(config, "interpolation", None)),
            "source": source,
            "files": _files_table(tmp / PARAMS_DIR),
        }
        (tmp / METADATA_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        old = None
        if target.exists():
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def read_metadata(directory: str | os.PathLike) -> dict:
    """The metadata JSON of a weights directory, checked for kind and format version."""
    d = Path(directory).expanduser()
    path = d / METADATA_FILE
    if not d.is_dir():
        raise FileFormatError(f"{d}: no such weights directory")
    if not path.is_file():
        raise FileFormatError(f"{d}: not a vimex weights directory (no {METADATA_FILE}); convert one with `vimex weights convert`")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FileFormatError(f"{path}: corrupt metadata ({err})") from None
    if not isinstance(meta, dict) or meta.get("kind") != KIND:
        raise FileFormatError(f"{path}: not vimex DINOv2 weights metadata")
    if meta.get("format_version") != FORMAT_VERSION:
        raise FileFormatError(
            f"{path}: weights format version {meta.get('format_version')}, this vimex_jax reads "
            f"version {FORMAT_VERSION}; convert the weights again"
        )
    return meta


def _check_files(d: Path, meta: dict, verify: bool) -> None:
    root = d / PARAMS_DIR
    for rel, info in meta.get("files", {}).items():
        f = root / rel
        if not f.is_file():
            raise FileFormatError(f"{f}: missing from the checkpoint")
        if f.stat().st_size != info["size"]:
            raise FileFormatError(
                f"{f}: truncated or altered ({f.stat().st_size} bytes, expected {info['size']})"
            )
        if verify and sha256_file(f) != info["sha256"]:
            raise FileFormatError(f"{f}: corrupt (sha256 differs from the one recorded at conversion)")


def _abstract_params(config: Any):
    """Shapes/dtypes the model expects, from its module's ``abstract_params`` (no memory used)."""
    module = importlib.import_module(type(config).__module__)
    abstract = getattr(module, "abstract_params", None)
    return None if abstract is None else abstract(config)


def load_params(directory: str | os.PathLike, *, verify: bool = True) -> tuple[Any, Any, dict]:
    """Read a weights directory written by :func:`save_params`.

    Returns ``(config, params, metadata)``, params in the tree type the model defines. ``verify`` re-hashes
    every file (a second per GB); sizes are always checked. Raises FileFormatError naming the
    damaged file, or the directory when the tree does not fit the model config.
    """
    import orbax.checkpoint as ocp

    d = Path(directory).expanduser().absolute()
    meta = read_metadata(d)
    config = _config_from_json(meta["config_class"], meta["config"], d / METADATA_FILE)
    _check_files(d, meta, verify)
    abstract = _abstract_params(config)
    try:
        with ocp.StandardCheckpointer() as ckpt:
            params = ckpt.restore(d / PARAMS_DIR, abstract)
    except Exception as err:  # orbax/tensorstore raise many kinds; all mean an unusable file
        raise FileFormatError(
            f"{d / PARAMS_DIR}: cannot restore the parameters for {meta.get('variant')} "
            f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        ) from None
    return config, params, meta

