"""Progress lines of long library calls: logged, and shown when the application configured no logging.

Library code logs with :func:`logging.getLogger` (``__name__``), never with
prefixed prints. A long call that was asked to report progress (``verbose=True``,
``progress=True``) wraps its work in :func:`shown`: if nothing in the program
handles the logger's records (no handler on it or any ancestor, i.e. no
:func:`logging.basicConfig`), its INFO lines go to ``stream`` for the duration
of the call, as the prints they replace did; otherwise the application's own
logging configuration decides.

Examples:
    >>> import io, logging
    >>> log, out = logging.getLogger("nowwam.example"), io.StringIO()
    >>> log.propagate = False  # as in a program that configured no logging (pytest configures some)
    >>> with shown(log, stream=out):
    ...     log.info("step 1 of 2")
    >>> log.info("not asked for: not shown")
    >>> out.getvalue()
    'step 1 of 2\\n'
"""
from __future__ import annotations

import contextlib
import logging
import sys
from collections.abc import Iterator
from typing import TextIO

__all__ = ["show_if_unhandled", "shown"]

_MARK = "_nowwam_shown"


def show_if_unhandled(logger: logging.Logger, stream: TextIO | None = None, fmt: str = "%(message)s") -> bool:
    """From now on, ``logger``'s INFO records reach ``stream`` if nothing else handles them (idempotent).

    For output that lasts as long as an object (a worker's stderr echoed for its lifetime), where
    :func:`shown`'s ``with`` block does not fit. Returns whether a handler was attached.
    """
    if logger.hasHandlers():
        return False
    handler = logging.StreamHandler(stream if stream is not None else sys.stdout)
    handler.setFormatter(logging.Formatter(fmt))
    setattr(handler, _MARK, True)
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
    return True


@contextlib.contextmanager
def shown(logger: logging.Logger, enabled: bool = True, stream: TextIO | None = None,
          fmt: str = "%(message)s") -> Iterator[bool]:
    """While inside, ``logger``'s INFO records reach ``stream`` (default ``sys.stdout``) if nothing else handles them.

    Yields whether a temporary handler was attached.
    """
    if not enabled or logger.hasHandlers():
        yield False
        return
    level, propagate = logger.level, logger.propagate
    # propagate off while shown: the root's last-resort handler would print WARNINGs a second time
    show_if_unhandled(logger, stream, fmt)
    try:
        yield True
    finally:
        for handler in [h for h in logger.handlers if getattr(h, _MARK, False)]:
            logger.removeHandler(handler)
        logger.setLevel(level)
        logger.propagate = propagate
