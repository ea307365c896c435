"""The describing tool in the browser (``vimex annotate``, paper section 4 and Figure 1).

:func:`open_workspace` opens (or creates) a task with its images and scribble folder;
:func:`make_server` serves it as a local single-user web app. See :mod:`vimex_jax.annotate.server`.
"""

from vimex_jax.annotate.server import MAX_BODY_BYTES, Workspace, make_server, open_workspace

__all__ = ["MAX_BODY_BYTES", "Workspace", "make_server", "open_workspace"]
