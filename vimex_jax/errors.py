"""Errors a user can act on.

Every check on user input raises a subclass of :class:`VimexError` whose message names the input and
what is wrong with it. The command line prints the message on one line and exits non-zero; library
callers can catch the class.
"""

from __future__ import annotations


class VimexError(Exception):
    """Base class of the errors that describe a user mistake or a damaged file."""


class InputError(VimexError, ValueError):
    """An argument has the wrong shape, dtype, range or content."""


class FileFormatError(VimexError):
    """A file is missing, truncated, corrupt, or of another format version."""


class MismatchError(VimexError):
    """Two artefacts that must agree do not (featurizer, descriptor size, format version)."""
