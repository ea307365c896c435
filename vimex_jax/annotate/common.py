"""What the annotation server's modules share: the refusal type, name rules, atomic writes.

:class:`HttpError` is how the workspace and the request guard refuse a request (a 4xx status
and a message the page shows); the HTTP handler turns it into ``{"error": message}``.
"""

from __future__ import annotations

import os
import re
import uuid
from pathlib import Path
from typing import Any

# A phone photo of 4000×3000 as a mask PNG is well under 1 MiB; 32 MiB leaves room for noisy
# drawings of large images while refusing accidental multi-gigabyte posts.
MAX_BODY_BYTES = 32 << 20
# Names from the page (objects, parts) become one path component each.
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9 _.\-]{0,63}$")


class HttpError(Exception):
    """A request the server refuses: ``status`` (4xx) and a message for the page."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def safe_name(name: Any, what: str) -> str:
    """A name usable as one path component, or HttpError 400 (no ``/``, ``..``, absolute paths)."""
    if not isinstance(name, str) or not NAME_PATTERN.match(name) or ".." in name:
        raise HttpError(400, f"{what} {name!r} is not allowed: use 1-64 letters, digits, spaces, '_', '-' or '.', "
                             "starting with a letter or digit, without '..'")
    return name


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a hidden temporary file and ``os.replace``."""
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise

