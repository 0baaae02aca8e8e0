"""Offline perturbations for the seven LIBERO-Plus categories, on any LIBERO task.

Simulator-side ones are :class:`~nowwam.envs.SimHook` objects (pass them as
``sim_hooks=``), image / text ones are TorchRL transforms (``pixel_transforms=``
for sensor noise, ``transforms=`` for language). All are seeded and take a
``level`` in ``1..5`` (sensor noise: severity ``1..10``).
"""
from nowwam.envs.perturbations.build import CATEGORY_OF, build_perturbations

__all__ = ["CATEGORY_OF", "build_perturbations"]
