"""Every LIBERO and LIBERO-Plus instruction, read from the installed packages.

The pocket stack captions its pretraining frames with these, and the tiny text
encoder's vocabulary (:mod:`nowwam.modules.encoders._tiny_vocab`) is built from
them so that no instruction word maps to ``<unk>``.
"""
from __future__ import annotations

import contextlib
import io

from nowwam.envs.libero import LIBERO_SUITES

__all__ = ["PRETRAIN_SUITES", "libero_instructions", "liberoplus_instructions", "all_instructions"]

#: Suites the pocket stack pretrains on: every LIBERO suite (the four evaluation suites and libero_90).
PRETRAIN_SUITES = LIBERO_SUITES


def _benchmarks():
    from torchrl.envs.libs.libero import _ensure_libero_config

    _ensure_libero_config()
    with contextlib.redirect_stdout(io.StringIO()):  # the benchmark registry prints one line per suite
        from libero.libero import benchmark

        return {name: cls() for name, cls in benchmark.get_benchmark_dict().items()}


def libero_instructions(suites=None) -> dict[str, list[str]]:
    """``{suite: [instruction of task 0, 1, ...]}`` for the installed LIBERO benchmark.

    Args:
        suites: suite names; ``None`` means every suite the installed
            distribution registers (LIBERO-PRO's variants included).

    Examples:
        >>> libero_instructions(["libero_object"])["libero_object"][0]  # doctest: +SKIP
        'pick up the alphabet soup and place it in the basket'
    """
    benches = _benchmarks()
    names = list(benches) if suites is None else list(suites)
    unknown = [s for s in names if s not in benches]
    if unknown:
        raise ValueError(f"unknown LIBERO suite(s) {unknown}; available: {sorted(benches)}")
    return {s: [benches[s].get_task(i).language for i in range(benches[s].n_tasks)] for s in names}


def liberoplus_instructions() -> list[str]:
    """Distinct instructions of the LIBERO-Plus protocol (base tasks and language rewrites)."""
    from nowwam.envs.liberoplus import liberoplus_protocol, task_instruction

    # language tasks carry a rewritten instruction; every other category the base task's
    return list(dict.fromkeys(task_instruction(task) for task in liberoplus_protocol()))


def all_instructions() -> list[str]:
    """Every distinct LIBERO (all registered suites) and LIBERO-Plus instruction, sorted."""
    out = {s for tasks in libero_instructions().values() for s in tasks}
    out.update(liberoplus_instructions())
    return sorted(out)
