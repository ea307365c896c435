"""The describing tool in the browser (``vimex annotate``, paper section 4 and Figure 1).

:func:`open_workspace` opens (or creates) a task with its images and scribble folder
(:mod:`vimex_jax.annotate.workspace`); :func:`make_server` serves it as a local single-user web
app (:mod:`vimex_jax.annotate.server`) behind a Host allow-list, a per-run token and an Origin
check (:mod:`vimex_jax.annotate.guard`).
"""

from vimex_jax.annotate.common import MAX_BODY_BYTES
from vimex_jax.annotate.guard import TOKEN_HEADER, RequestGuard
from vimex_jax.annotate.server import AnnotateServer, make_server
from vimex_jax.annotate.workspace import Workspace, open_workspace

__all__ = ["MAX_BODY_BYTES", "TOKEN_HEADER", "AnnotateServer", "RequestGuard", "Workspace", "make_server",
           "open_workspace"]
