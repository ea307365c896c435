"""Files and directories that land whole or not at all, and the checks that find damage.

Every on-disk artefact of vimex_jax (converted weights, negative-store chunks, task
descriptions) is a directory with a JSON manifest. They share one implementation:

- :func:`atomic_directory` writes a directory under a temporary sibling name
  (``.NAME.tmp-*``), fsyncs every file and folder in it and renames it into place. With
  ``replace=True`` an existing directory is first renamed aside (``.NAME.old-*``) and removed
  once the new one is in place; :func:`recover` moves an aside copy back when a crash fell
  between the two renames. A crash at any moment leaves the old version or the new one.
- :func:`write_manifest` / :func:`read_manifest` write a manifest atomically (temporary file,
  fsync, rename) and read it back checking, in this order, that it is JSON, its format name,
  its format version (a future version may change the rest, so it is checked before anything
  else) and its own checksum: the manifest stores the sha256 of its canonical JSON form under
  :data:`SELF_HASH_KEY`, so a flipped digit in a count, a size or a statistic is found.
  A manifest without that key (hand-written, or written before it existed) is read unchecked.
- :func:`files_table` / :func:`check_files` record and check the size and sha256 of payload
  files; a missing, truncated or altered file raises :class:`FileFormatError` naming it.

Crash injection: the writers call :func:`_crash_point` with the name of the stage they have
reached — ``"payload"`` (everything but the manifest written), ``"staged"`` (the temporary
directory complete and synced, not yet renamed), ``"aside"`` (the old directory renamed
aside, the new one not yet in place). It does nothing; tests replace it (the ``crash_at`` and
``fail_at`` fixtures in tests/conftest.py) to stop a write exactly there.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Iterator, Mapping

from vimex_jax.errors import FileFormatError, VimexError

SELF_HASH_KEY = "manifest_sha256"
_HASH_BLOCK = 1 << 24


def _crash_point(stage: str) -> None:
    """Hook at the named stage of a write (module docstring); a no-op outside tests."""


# -- files -----------------------------------------------------------------------------------------


def sha256_file(path: str | os.PathLike, offset: int = 0, length: int | None = None) -> str:
    """Hex sha256 of a file, or of ``length`` bytes from ``offset``, read in 16 MiB blocks.

    A file shorter than the range hashes what is there (the digest then differs).
    """
    h = hashlib.sha256()
    with open(path, "rb") as f:
        f.seek(offset)
        left = os.fstat(f.fileno()).st_size - offset if length is None else length
        while left > 0:
            block = f.read(min(_HASH_BLOCK, left))
            if not block:
                break
            h.update(block)
            left -= len(block)
    return h.hexdigest()


def write_synced(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to a new file ``path`` and fsync it."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def fsync_dir(path: str | os.PathLike) -> None:
    """fsync a directory, so the names created or renamed in it survive a power loss."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: str | os.PathLike) -> None:
    """fsync every file and directory under ``root`` (deepest first), then ``root``."""
    root = Path(root)
    for p in sorted(root.rglob("*"), reverse=True):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
        elif p.is_dir():
            fsync_dir(p)
    fsync_dir(root)


def write_file_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path`` by ``data`` through a unique temporary file, fsync and a rename."""
    path = os.fspath(path)
    tmp = f"{path}.tmp-{uuid.uuid4().hex}"
    try:
        write_synced(tmp, data)
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
    fsync_dir(os.path.dirname(os.path.abspath(path)))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (no self checksum: see :func:`write_manifest`)."""
    write_file_atomic(path, json.dumps(obj, indent=1, sort_keys=True).encode())


def files_table(root: str | os.PathLike, base: str | os.PathLike | None = None) -> dict[str, dict]:
    """``{relative path: {"size", "sha256"}}`` of every file under ``root``, paths relative to
    ``base`` (default ``root``), sorted; {} when ``root`` does not exist."""
    root = Path(root)
    base = root if base is None else Path(base)
    if not root.exists():
        return {}
    return {
        f.relative_to(base).as_posix(): {"size": f.stat().st_size, "sha256": sha256_file(f)}
        for f in sorted(p for p in root.rglob("*") if p.is_file())
    }


def check_file(path: str | os.PathLike, size: int | None, sha256: str | None, what: str) -> None:
    """Raise FileFormatError unless ``path`` exists with this size and sha256 (None: unchecked).

    ``what`` names the artefact in the message ("checkpoint", "negative store's chunk 3").
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise FileFormatError(f"{p}: missing from the {what}")
    have = os.path.getsize(p)
    if size is not None and have != size:
        raise FileFormatError(f"{p}: {have} bytes, the {what} records {size} (truncated or altered)")
    if sha256 is not None and sha256_file(p) != sha256:
        raise FileFormatError(f"{p}: checksum mismatch (corrupt: its sha256 differs from the one the {what} records)")


def check_files(base: str | os.PathLike, expected: Mapping[str, tuple[int | None, str | None]], what: str) -> None:
    """:func:`check_file` for every ``{relative path: (size, sha256)}``, in the given order."""
    for rel, (size, digest) in expected.items():
        check_file(Path(base) / rel, size, digest, what)


# -- manifests -------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ManifestKind:
    """What a manifest must say to be read: its file name, format name and version.

    ``noun`` names the artefact in messages ("negative store"); ``version_error`` is the
    class raised for another format version; the hints end the "missing" and "version"
    messages with what the user can do.
    """

    file: str
    noun: str
    format_key: str
    format: str
    version_key: str
    version: int
    version_error: type[VimexError] = FileFormatError
    missing_hint: str = ""
    version_hint: str = ""


def _canonical(obj: dict) -> bytes:
    body = {k: v for k, v in obj.items() if k != SELF_HASH_KEY}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


def write_manifest(path: str | os.PathLike, obj: dict) -> None:
    """Write manifest ``obj`` (a JSON-ready dict) atomically to ``path``, with its own checksum.

    Calls the ``"payload"`` crash point first: every file the manifest describes is written.
    """
    _crash_point("payload")
    body = {k: v for k, v in obj.items() if k != SELF_HASH_KEY}
    body[SELF_HASH_KEY] = hashlib.sha256(_canonical(body)).hexdigest()
    write_file_atomic(path, json.dumps(body, indent=1).encode())


def read_manifest(directory: str | os.PathLike, kind: ManifestKind) -> dict:
    """The manifest of ``directory`` (without its checksum key), checked as the module says.

    Raises FileFormatError naming the directory or the file (``kind.version_error`` for
    another format version).
    """
    d = os.fspath(directory)
    path = os.path.join(d, kind.file)
    if not os.path.isdir(d):
        raise FileFormatError(f"{d}: no such {kind.noun} (the directory does not exist)")
    if not os.path.isfile(path):
        raise FileFormatError(f"{d}: not a {kind.noun} ({kind.file} is missing){kind.missing_hint}")
    try:
        with open(path, "rb") as f:
            man = json.loads(f.read())
    except (OSError, ValueError) as err:  # ValueError: bad JSON or bad UTF-8
        raise FileFormatError(f"{path}: corrupt metadata ({err}); the {kind.noun} is damaged") from None
    got = man.get(kind.format_key) if isinstance(man, dict) else None
    if got != kind.format:
        raise FileFormatError(f"{path}: not {kind.noun} metadata ({kind.format_key} is {got!r}, expected {kind.format!r})")
    version = man.get(kind.version_key)
    if version != kind.version:
        raise kind.version_error(
            f"{path}: {kind.noun} format version {version}, this vimex_jax reads version {kind.version}{kind.version_hint}"
        )
    if SELF_HASH_KEY in man:
        if man.pop(SELF_HASH_KEY) != hashlib.sha256(_canonical(man)).hexdigest():
            raise FileFormatError(f"{path}: checksum mismatch (the {kind.noun} metadata is altered or damaged)")
    return man


# -- directories -----------------------------------------------------------------------------------


def _remove_siblings(target: Path, tag: str) -> None:
    for stale in target.parent.glob(f".{target.name}.{tag}-*"):
        shutil.rmtree(stale, ignore_errors=True)


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike, *, replace: bool = True) -> Iterator[Path]:
    """Yield an empty temporary directory that becomes ``target`` when the block ends.

    The caller writes every file (the manifest last, with :func:`write_manifest`); on a normal
    exit the tree is fsynced and renamed into place. ``replace=True`` swaps out an existing
    ``target`` (and first removes temporaries left by crashed writers of the same target);
    ``replace=False`` raises FileExistsError when ``target`` already exists (another writer
    won), removing ours. Any exception in the block removes the temporary directory and
    leaves ``target`` as it was.
    """
    target = Path(target).absolute()
    target.parent.mkdir(parents=True, exist_ok=True)
    if replace:
        _remove_siblings(target, "tmp")
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
        fsync_tree(tmp)
        _crash_point("staged")
        if not replace:
            try:
                os.rename(tmp, target)
            except OSError:
                if target.exists():
                    raise FileExistsError(f"{target}: already written by another process") from None
                raise
        elif target.exists():
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:8]}"
            os.rename(target, old)
            try:
                _crash_point("aside")
                os.rename(tmp, target)
            except BaseException:
                os.rename(old, target)  # an error, not a crash: put the old version back
                raise
            fsync_dir(target.parent)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, target)
        fsync_dir(target.parent)
        if replace:
            _remove_siblings(target, "old")
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def recover(target: str | os.PathLike, marker: str) -> Path:
    """Undo a crash between :func:`atomic_directory`'s two renames.

    When ``target`` is missing but an aside copy ``.NAME.old-*`` holding ``marker`` (its
    manifest file) exists, the newest such copy is moved back. Returns ``target`` (existing
    or not: the caller's read says what is missing).
    """
    target = Path(target)
    if target.exists():
        return target
    aside = [p for p in target.parent.glob(f".{target.name}.old-*") if (p / marker).is_file()]
    if aside:
        os.rename(max(aside, key=lambda p: p.stat().st_mtime), target)
    return target
