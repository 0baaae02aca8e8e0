"""Option values that were renamed: the old name still works, with a warning, and means the new one.

Each module that interprets an option set keeps its own ``{old: new}`` table
next to the set (e.g. :data:`nowwam.envs.libero.RENAMED_STEP_LIMITS`) and
passes every incoming value through :func:`renamed_value`, so configs,
checkpoints and scripts written with an old name still load, resume and run.

Examples:
    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     renamed_value("authors", {"authors": "long"}, "max_steps")
    'long'
    >>> str(caught[0].message)
    "max_steps='authors' is a deprecated name; use 'long' (the same setting)"
    >>> renamed_value("standard", {"authors": "long"}, "max_steps")
    'standard'
"""
from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

__all__ = ["renamed_value"]


def renamed_value(value: Any, renamed: Mapping[str, str], what: str, *, stacklevel: int = 3) -> Any:
    """``renamed[value]`` (with a :class:`FutureWarning` naming both) when ``value`` is an old name, else ``value``.

    Args:
        value: the value given (anything: only strings are looked up).
        renamed: ``{old name: current name}`` of one option set.
        what: the option, for the warning (``"data.normalizer"``, ``"--protocol"``...).
        stacklevel: passed to :func:`warnings.warn` (the default points at the caller's caller).
    """
    if isinstance(value, str) and value in renamed:
        new = renamed[value]
        # FutureWarning, not DeprecationWarning: the person who wrote the config should see it
        warnings.warn(f"{what}={value!r} is a deprecated name; use {new!r} (the same setting)", FutureWarning,
                      stacklevel=stacklevel)
        return new
    return value
