"""Per-field rules of the training configs: allowed values, and what a change means on resume.

Each config field has one :class:`FieldRule`: a check of its type and range
(run on every assignment, construction included) and its *resume class*:

* ``FATAL``: the field changes the model, the objective or the data; a run
  folder holding another value cannot be continued with this one.
* ``HARMLESS``: a budget, cadence, logging or memory knob; resuming with a
  new value is fine (the new value is recorded).

Examples:
    >>> rule = fatal(integer(lo=1))
    >>> rule.check("train.steps", 5)
    5
    >>> rule.check("train.steps", -1)
    Traceback (most recent call last):
    ...
    nowwam.training.config_rules.ConfigError: train.steps=-1: expected an int >= 1
    >>> harmless(real(lo=0.0, lo_open=True)).check("optim.lr", 3)  # ints are widened to float
    3.0
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from nowwam.renamed import renamed_value

__all__ = [
    "index_list",
    "ConfigError",
    "FATAL",
    "HARMLESS",
    "FieldRule",
    "fatal",
    "harmless",
    "integer",
    "real",
    "choice",
    "choice_from",
    "boolean",
    "text",
    "optional",
    "mapping",
    "pair",
    "instance_of",
]

FATAL = "fatal"
HARMLESS = "harmless"


class ConfigError(ValueError):
    """A config value outside what its field allows (the message names the field and the range)."""


@dataclass(frozen=True)
class Check:
    """``convert(value) -> (allowed, value to store)``; ``allowed`` describes the range in words.

    ``options`` (a fixed choice only): the allowed values, for a CLI's ``choices``;
    ``renamed``: ``{old name: current name}`` accepted with a warning and stored as the current name.
    """

    allowed: str
    convert: Callable[[Any], tuple[bool, Any]]
    options: tuple[str, ...] | None = None
    renamed: Mapping[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class FieldRule:
    check_value: Check
    on_resume: str

    def check(self, name: str, value: Any) -> Any:
        value = renamed_value(value, self.check_value.renamed, name, stacklevel=4)
        ok, out = self.check_value.convert(value)
        if not ok:
            raise ConfigError(f"{name}={value!r}: expected {self.check_value.allowed}")
        return out

    def canonical(self, value: Any) -> Any:
        """``value`` under its current name (an old, renamed name mapped quietly): for comparing stored configs."""
        renamed = self.check_value.renamed
        return renamed.get(value, value) if isinstance(value, str) else value


def fatal(check: Check) -> FieldRule:
    """A field that changes the model, objective or data: a different value refuses to resume."""
    return FieldRule(check, FATAL)


def harmless(check: Check) -> FieldRule:
    """A budget / cadence / logging / memory field: may change between resumes."""
    return FieldRule(check, HARMLESS)


def _range_text(lo, hi, lo_open, hi_open) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo:g}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi:g}")
    return " and ".join(parts)


def _in_range(v, lo, hi, lo_open, hi_open) -> bool:
    if lo is not None and (v < lo or (lo_open and v == lo)):
        return False
    return not (hi is not None and (v > hi or (hi_open and v == hi)))


def integer(lo: int | None = None, hi: int | None = None) -> Check:
    """An ``int`` (not a bool, not a float) in ``[lo, hi]``."""
    rng = _range_text(lo, hi, False, False)

    def convert(v):
        ok = isinstance(v, int) and not isinstance(v, bool) and _in_range(v, lo, hi, False, False)
        return ok, v

    return Check(f"an int {rng}".strip(), convert)


def real(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False,
         allow_inf: bool = False) -> Check:
    """A finite number (ints widened to float) in the given range."""
    rng = _range_text(lo, hi, lo_open, hi_open)
    what = "a number" if allow_inf else "a finite number"

    def convert(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return False, v
        v = float(v)
        if math.isnan(v) or (math.isinf(v) and not allow_inf):
            return False, v
        return _in_range(v, lo, hi, lo_open, hi_open), v

    return Check(f"{what} {rng}".strip(), convert)


def choice(*options: str, renamed: Mapping[str, str] | None = None) -> Check:
    """One of fixed strings; ``renamed``: old names still accepted (with a warning) as the new ones.

    Pass the option set of the module that interprets the value (``choice(*ROPE_SLOTS)``), so that
    the set is written once.

    Examples:
        >>> import warnings
        >>> rule = fatal(choice("sequence", "edit_reference", renamed={"authors": "edit_reference"}))
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("ignore")
        ...     rule.check("model.rope_slots", "authors")
        'edit_reference'
        >>> rule.check_value.options, rule.canonical("authors")
        (('sequence', 'edit_reference'), 'edit_reference')
    """
    options = tuple(options)
    renamed = dict(renamed or {})
    unknown = sorted(set(renamed.values()) - set(options))
    if unknown:
        raise ValueError(f"renamed values must map to options {options}, got {unknown}")
    return Check(f"one of {', '.join(map(repr, options))}", lambda v: (isinstance(v, str) and v in options, v),
                 options=options, renamed=renamed)


def choice_from(describe: str, options: Callable[[], Iterable[str]]) -> Check:
    """One of a registry's names, read when checked (e.g. the registered backbones)."""

    def convert(v):
        return isinstance(v, str) and v in set(options()), v

    return Check(describe, convert)


def boolean() -> Check:
    return Check("true or false", lambda v: (isinstance(v, bool), v))


def text(nonempty: bool = True, pattern: str | None = None, describe: str | None = None) -> Check:
    """A string (non-empty by default), optionally matching a regular expression (``describe``: in words)."""
    import re

    what = "a non-empty string" if nonempty else "a string"
    if pattern is not None:
        what = describe or f"{what} matching {pattern!r}"

    def convert(v):
        ok = isinstance(v, str) and (v != "" or not nonempty)
        return ok and (pattern is None or re.fullmatch(pattern, v) is not None), v

    return Check(what, convert)


def optional(check: Check) -> Check:
    """``None`` or what ``check`` allows."""
    # a fixed choice keeps its options (for a CLI's ``choices``; None is the flag left out)
    return Check(f"None or {check.allowed}", lambda v: (True, None) if v is None else check.convert(v),
                 options=check.options, renamed=check.renamed)


def mapping() -> Check:
    return Check("a dict", lambda v: (isinstance(v, dict), v))


def pair(check: Check) -> Check:
    """Two values (list or tuple, stored as a tuple), each allowed by ``check``."""

    def convert(v):
        if not isinstance(v, (list, tuple)) or len(v) != 2:
            return False, v
        done = [check.convert(x) for x in v]
        return all(ok for ok, _ in done), tuple(x for _, x in done)

    return Check(f"a pair of ({check.allowed})", convert)


def index_list() -> Check:
    """A non-empty list of distinct ints >= 0 (stored as a sorted list), e.g. the dims a normaliser touches.

    Examples:
        >>> index_list().convert([9, 0, 1])
        (True, [0, 1, 9])
        >>> index_list().convert([0, 0])[0], index_list().convert([-1])[0], index_list().convert("0,1")[0]
        (False, False, False)
    """

    def convert(v):
        if not isinstance(v, (list, tuple)) or not v:
            return False, v
        if not all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in v) or len(set(v)) != len(v):
            return False, v
        return True, sorted(v)

    return Check("a non-empty list of distinct ints >= 0", convert)


def instance_of(kind: type) -> Check:
    return Check(f"a {kind.__name__}", lambda v: (isinstance(v, kind), v))
