"""The benchmarks, each defined once (see ``base.py``); the registry the CLI, tables and tutorials read.

Adding a benchmark is one new file here building a :class:`Benchmark` and one line in :data:`BENCHMARKS`;
adding a LIBERO-Plus category is one name in :data:`nowwam.envs.liberoplus.CATEGORIES` and its header in
``liberoplus.py``.
"""
from nowwam.eval.benchmarks.base import METRICS, Benchmark, EvalChoices
from nowwam.eval.benchmarks.libero import LIBERO, LIBERO_RENDER_SIZE, libero_render_size
from nowwam.eval.benchmarks.liberoplus import LIBERO_PLUS
from nowwam.eval.benchmarks.robocasa import ROBOCASA

__all__ = ["BENCHMARKS", "LIBERO", "LIBERO_PLUS", "LIBERO_RENDER_SIZE", "METRICS", "ROBOCASA", "Benchmark",
           "EvalChoices", "libero_render_size"]

#: ``--benchmark`` value -> its object
BENCHMARKS: dict[str, Benchmark] = {b.name: b for b in (LIBERO, LIBERO_PLUS, ROBOCASA)}
