"""The registration's refusal: evidence too weak or ambiguous to name the mold's pose."""

from __future__ import annotations

from plans.errors import LayupError


class RegistrationError(LayupError):
    """The measured data cannot pin the mold's pose down; nothing was estimated.

    The message is one line naming the problem and what to do about it (the CLI prints it
    and exits 2). A registration never answers with a pose it cannot vouch for.
    """
