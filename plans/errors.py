"""The project's error tree.

Every error a user can cause (a bad file, an impossible request) derives from
:class:`LayupError`; the CLI turns those into one line on stderr and exit code 2.
Anything else is a bug and exits 1.
"""

from __future__ import annotations


class LayupError(Exception):
    """Root of every error caused by the user's input or request."""


class JobError(LayupError):
    """A job file is missing, malformed or holds an invalid value."""


class MoldError(LayupError):
    """A mold cannot be loaded or is not usable (degenerate, non-finite, undercut)."""


class InfeasibleError(LayupError):
    """A request is well-formed but cannot be satisfied (a ply that cannot be draped, ...)."""
