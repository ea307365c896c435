"""Fetching official DINOv2 checkpoints: resumable, atomic, checked downloads.

The URLs live in ``weights/manifest.json`` (one entry per hub variant). A download streams into
``FILE.part`` and asks the server for the remaining bytes (HTTP Range) when a ``.part`` is
already there, so an interrupted download continues where it stopped. Only a complete file,
checked against the manifest's size and sha256 where it gives them, is renamed to ``FILE``.
Nothing here runs at test or inference time: weights are converted once, then read locally.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import re
import urllib.error
import urllib.request
from pathlib import Path

from vimex_jax.errors import FileFormatError, InputError

URL_PATTERN = "https://dl.fbaipublicfiles.com/dinov2/{base}/{file}_pretrain.pth"
MANIFEST_PATH = Path(__file__).resolve().parents[2] / "weights" / "manifest.json"


class DownloadError(FileFormatError):
    """A download stopped before the file was complete, or the server refused it."""


def cache_dir() -> Path:
    """Where converted and raw weights go: ``$VIMEX_CACHE/weights`` or ``~/.cache/vimex_jax/weights``."""
    root = os.environ.get("VIMEX_CACHE")
    if root:
        return Path(root).expanduser() / "weights"
    return Path.home() / ".cache" / "vimex_jax" / "weights"


def load_manifest(path: str | os.PathLike | None = None) -> dict[str, dict]:
    """Name → entry (``url``, ``variant``, optional ``size``/``sha256``) from the manifest JSON.

    Without a manifest file (an installed wheel has no ``weights/`` folder) the official URL
    pattern gives the eight hub variants.
    """
    p = Path(path) if path is not None else MANIFEST_PATH
    if not p.is_file():
        if path is not None:
            raise FileFormatError(f"{p}: no such weights manifest")
        from vimex_jax.backbone.dinov2 import VARIANTS

        return {
            v: {"name": v, "variant": v, "url": URL_PATTERN.format(base=v.removesuffix("_reg"), file=v.replace("_reg", "_reg4"))}
            for v in VARIANTS
        }
    try:
        data = json.loads(p.read_text())
        entries = data["weights"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise FileFormatError(f"{p}: not a weights manifest ({err})") from None
    return {e["name"]: e for e in entries}


def manifest_entry(name: str, manifest: dict[str, dict] | None = None) -> dict:
    """The manifest entry of ``name``; InputError listing the known names otherwise."""
    manifest = load_manifest() if manifest is None else manifest
    if name not in manifest:
        raise InputError(f"unknown weights {name!r}; known: {', '.join(sorted(manifest))} (or pass --url)")
    return manifest[name]


def _content_range_start_total(header: str | None) -> tuple[int | None, int | None]:
    m = re.match(r"bytes (\d+)-\d+/(\d+|\*)", header or "")
    if not m:
        return None, None
    return int(m.group(1)), (None if m.group(2) == "*" else int(m.group(2)))


def download(
    url: str,
    dest: str | os.PathLike,
    *,
    size: int | None = None,
    sha256: str | None = None,
    progress: bool = True,
    chunk_bytes: int = 1 << 20,
    timeout: float = 60.0,
) -> Path:
    """Download ``url`` to ``dest``, resuming a ``dest.part`` left by an earlier try.

    ``size``/``sha256``: what the finished file must have (checked when given; a wrong file is
    deleted). Raises DownloadError when the connection drops (the ``.part`` is kept: call again
    to continue) or the server answers with an error; FileFormatError on a size/sha256 mismatch.
    An existing ``dest`` is returned as it is.
    """
    from tqdm import tqdm

    dest = Path(dest).expanduser()
    if dest.exists():
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    have = part.stat().st_size if part.exists() else 0
    headers = {"User-Agent": "vimex_jax", "Accept-Encoding": "identity"}
    if have:
        headers["Range"] = f"bytes={have}-"
    try:
        resp = urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=timeout)
    except urllib.error.HTTPError as err:
        if err.code == 416 and have:
            # The .part already holds every byte: the last try died between the read and the rename.
            total = have
            resp = None
        else:
            raise DownloadError(f"{url}: server answered {err.code} {err.reason}") from None
    except (urllib.error.URLError, OSError) as err:
        reason = getattr(err, "reason", err)
        raise DownloadError(f"{url}: cannot connect ({reason}); rerun to resume") from None

    if resp is not None:
        with resp:
            start, total = _content_range_start_total(resp.headers.get("Content-Range"))
            if resp.status == 206 and start == have:
                mode = "ab"
            else:
                # The server ignored the Range request: start over.
                have, mode = 0, "wb"
                length = resp.headers.get("Content-Length")
                total = int(length) if length is not None else None
            bar = tqdm(
                total=total, initial=have, unit="B", unit_scale=True, unit_divisor=1024,
                desc=dest.name, disable=not progress, leave=False,
            )
            try:
                with open(part, mode) as f, bar:
                    while True:
                        block = resp.read(chunk_bytes)
                        if not block:
                            break
                        f.write(block)
                        bar.update(len(block))
            except (OSError, http.client.HTTPException) as err:
                got = part.stat().st_size if part.exists() else 0
                raise DownloadError(
                    f"{url}: download interrupted after {got} of {total or '?'} bytes "
                    f"({type(err).__name__}); rerun to resume from {part}"
                ) from None
    got = part.stat().st_size
    expected = size if size is not None else total
    if expected is not None and got < expected:
        raise DownloadError(f"{url}: download stopped after {got} of {expected} bytes; rerun to resume from {part}")
    if size is not None and got != size:
        part.unlink()
        raise FileFormatError(f"{url}: downloaded {got} bytes but the manifest says {size}; deleted {part}")
    if sha256 is not None:
        h = hashlib.sha256()
        with open(part, "rb") as f:
            while block := f.read(chunk_bytes):
                h.update(block)
        if h.hexdigest() != sha256.lower():
            part.unlink()
            raise FileFormatError(f"{url}: sha256 {h.hexdigest()} differs from the manifest's {sha256}; deleted {part}")
    os.replace(part, dest)
    return dest


def fetch(name: str, *, url: str | None = None, raw_dir: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """Download the raw checkpoint of manifest entry ``name`` (or from ``url``) into the cache.

    The manifest's size/sha256 are checked only for its own URL: an override may serve a mirror
    with another build of the file.
    """
    size = sha = None
    if url is None:
        entry = manifest_entry(name)
        url, size, sha = entry["url"], entry.get("size"), entry.get("sha256")
    raw_dir = Path(raw_dir) if raw_dir is not None else cache_dir() / "raw"
    filename = url.split("?")[0].rstrip("/").rsplit("/", 1)[-1] or f"{name}.pth"
    return download(url, raw_dir / filename, size=size, sha256=sha, progress=progress)
