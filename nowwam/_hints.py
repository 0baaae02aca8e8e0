"""The "did you mean ...?" hint that error messages about a mistyped name share."""
from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = ["did_you_mean"]


def did_you_mean(value: object, options: Iterable[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest option, or ``""`` when none is close.

    Examples:
        >>> did_you_mean("libero_gaol", ["libero_goal", "libero_10"])
        "; did you mean 'libero_goal'?"
        >>> did_you_mean("zzz", ["libero_goal"])
        ''
    """
    close = difflib.get_close_matches(str(value), list(options), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""
