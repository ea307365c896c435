"""Converted DINOv2 parameters on disk: an orbax checkpoint plus a JSON of what it is.

A weights directory holds::

    DIR/vimex_weights.json   format version, variant, model config, source file name and
                             sha256, position-embedding interpolation policy, and the size and
                             sha256 of every file under params/
    DIR/params/              orbax StandardCheckpointer tree of the converted parameters

It is written with :func:`vimex_jax.storage.atomic_directory` (a temporary sibling directory
renamed into place), so a crash leaves either the old directory or the new one, never half of
one. Loading checks the metadata (format version, its own checksum), every file's size and (by
default) sha256, and the restored tree against the model's own parameter shapes; any damage
raises :class:`~vimex_jax.errors.FileFormatError` naming the file.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import os
from pathlib import Path
from typing import Any

from vimex_jax import storage
from vimex_jax.errors import FileFormatError, InputError
from vimex_jax.storage import sha256_file

FORMAT_VERSION = 1
METADATA_FILE = "vimex_weights.json"
PARAMS_DIR = "params"
KIND = "vimex_jax.dinov2_params"
_MANIFEST = storage.ManifestKind(
    file=METADATA_FILE, noun="weights directory", format_key="kind", format=KIND,
    version_key="format_version", version=FORMAT_VERSION,
    missing_hint="; convert one with `vimex weights convert`", version_hint="; convert the weights again",
)

__all__ = ["FORMAT_VERSION", "METADATA_FILE", "PARAMS_DIR", "load_params", "read_metadata", "save_params", "sha256_file"]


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
    with storage.atomic_directory(target) as tmp:
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp / PARAMS_DIR, params)
            ckpt.wait_until_finished()
        source = None
        if source_path is not None:
            src = Path(source_path)
            source = {"name": src.name, "sha256": sha256_file(src), "size": src.stat().st_size}
        meta = {
            "kind": KIND,
            "format_version": FORMAT_VERSION,
            "variant": getattr(config, "variant", None),
            "config_class": f"{type(config).__module__}.{type(config).__qualname__}",
            "config": _config_to_json(config),
            "interpolation": _plain(getattr(config, "interpolation", None)),
            "source": source,
            "files": storage.files_table(tmp / PARAMS_DIR),
        }
        storage.write_manifest(tmp / METADATA_FILE, meta)
    return target


def read_metadata(directory: str | os.PathLike) -> dict:
    """The metadata JSON of a weights directory, checked for kind, format version and checksum.

    A crash between an overwrite's two renames is repaired first (the previous copy returns).
    """
    d = storage.recover(Path(directory).expanduser(), METADATA_FILE)
    return storage.read_manifest(d, _MANIFEST)


def _check_files(d: Path, meta: dict, verify: bool) -> None:
    try:
        table = {rel: (int(info["size"]), info["sha256"] if verify else None) for rel, info in meta["files"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise FileFormatError(f"{d / METADATA_FILE}: incomplete metadata ({type(err).__name__}: {err})") from None
    storage.check_files(d / PARAMS_DIR, table, "checkpoint")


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
    config = _config_from_json(str(meta.get("config_class")), meta.get("config") or {}, d / METADATA_FILE)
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

