"""Distractor objects (LIBERO-Plus "Layout", added-object part) from installed LIBERO objects.

Distractors change the MuJoCo model, so they are a build option, not a hook:
:class:`Distractors` rewrites the task's BDDL file (new objects, each in a
small new region on the task's table) and the env is built from the rewritten
file. LIBERO samples the placement (rejecting collisions); the stored init
states no longer fit the larger state, so such episodes start from that seeded
sampling instead, as LIBERO-Plus' own added-object tasks must.
"""
from __future__ import annotations

import hashlib
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nowwam.envs.perturbations._base import check_level

__all__ = ["DEFAULT_DISTRACTOR_POOL", "Distractors"]

#: Free-standing objects of the standard LIBERO asset tree (HOPE grocery items, a few scanned objects).
DEFAULT_DISTRACTOR_POOL = (
    "alphabet_soup", "bbq_sauce", "butter", "chocolate_pudding", "cream_cheese", "ketchup", "macaroni_and_cheese",
    "milk", "orange_juice", "popcorn", "salad_dressing", "tomato_sauce", "white_bowl", "yellow_bowl", "red_bowl",
)


def _block(text: str, head: str) -> tuple[int, int]:
    """``(start, end)`` of the balanced ``(head ...)`` s-expression in ``text``."""
    start = text.find(f"({head}")
    if start < 0:
        raise ValueError(f"BDDL has no ({head} ...) block")
    depth = 0
    for index in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[index], 0)
        if depth == 0:
            return start, index
    raise ValueError(f"unbalanced ({head} ...) block")


@dataclass
class Distractors:
    """Add ``n`` distractor objects to a LIBERO task.

    Args:
        n: number of objects (default ``level``).
        level: 1..5, used for ``n`` when ``n`` is not given.
        categories: object categories to draw from (default
            :data:`DEFAULT_DISTRACTOR_POOL`, minus categories already in the task).
        seed: seed of the choice of objects and regions.
        extent: half sizes ``(x, y)`` of the table area used for placements (m).
        min_gap: minimum distance (m) between a new region and the existing ones.

    Examples:
        >>> text = Distractors(n=1, seed=0).rewrite(_EXAMPLE)
        >>> "nowwam_distractor_1 - " in text and "(On nowwam_distractor_1 main_table_nowwam_distractor_region_1)" in text
        True
    """

    n: int | None = None
    level: int = 2
    categories: Sequence[str] | None = None
    seed: int = 0
    extent: tuple[float, float] = (0.25, 0.3)
    min_gap: float = 0.1

    def __post_init__(self) -> None:
        check_level(self.level)
        self.n = int(self.n if self.n is not None else self.level)
        if self.n < 1:
            raise ValueError(f"n must be >= 1, got {self.n}")

    def rewrite(self, text: str) -> str:
        """Return ``text`` (a BDDL problem) with the distractors added."""
        rng = np.random.default_rng(self.seed)
        rs, re_ = _block(text, ":regions")
        regions = text[rs:re_]
        targets = re.findall(r"\(:target\s+(\w+)\)", regions)
        if not targets:
            raise ValueError("BDDL regions name no (:target ...) table")
        table = max(set(targets), key=targets.count)
        centres = [((a + c) / 2, (b + d) / 2) for a, b, c, d in
                   (map(float, m) for m in re.findall(r"\(\s*(-?[\d.e-]+)\s+(-?[\d.e-]+)\s+(-?[\d.e-]+)\s+(-?[\d.e-]+)\s*\)", regions))]
        os_, oe = _block(text, ":objects")
        present = set(re.findall(r"-\s+(\w+)", text[os_:oe]))
        pool = [c for c in (self.categories or DEFAULT_DISTRACTOR_POOL) if c not in present]
        if len(pool) < 1:
            raise ValueError("no distractor categories left (all already in the task)")
        chosen = [pool[i] for i in rng.choice(len(pool), size=self.n, replace=len(pool) < self.n)]
        new_regions, new_objects, new_init = [], [], []
        for k, category in enumerate(chosen, 1):
            for _ in range(200):
                x, y = rng.uniform(-self.extent[0], self.extent[0]), rng.uniform(-self.extent[1], self.extent[1])
                if all(np.hypot(x - cx, y - cy) >= self.min_gap for cx, cy in centres):
                    break
            else:
                raise ValueError(f"no free table spot for distractor {k} (min_gap={self.min_gap})")
            centres.append((x, y))
            name, region = f"nowwam_distractor_{k}", f"nowwam_distractor_region_{k}"
            new_regions.append(
                f"      ({region}\n          (:target {table})\n          (:ranges (\n"
                f"              ({x - 0.01:.4f} {y - 0.01:.4f} {x + 0.01:.4f} {y + 0.01:.4f})\n            )\n          )\n      )\n"
            )
            new_objects.append(f"    {name} - {category}\n")
            new_init.append(f"    (On {name} {table}_{region})\n")
        # insert from the end of the text backwards so earlier offsets stay valid
        is_, ie = _block(text, ":init")
        edits = sorted([(re_, "".join(new_regions)), (oe, "".join(new_objects)), (ie, "".join(new_init))], reverse=True)
        for offset, insert in edits:
            text = text[:offset] + insert + text[offset:]
        self.params = {"table": table, "objects": dict(zip([f"nowwam_distractor_{k}" for k in range(1, self.n + 1)], chosen)),
                       "positions": [list(map(float, c)) for c in centres[-self.n:]]}
        return text

    def write(self, bddl_file: str | Path, out_dir: str | Path | None = None) -> Path:
        """Write the rewritten BDDL next to a cache; returns its path."""
        bddl_file = Path(bddl_file)
        text = self.rewrite(bddl_file.read_text())
        digest = hashlib.sha1(text.encode()).hexdigest()[:12]
        out_dir = Path(out_dir) if out_dir is not None else Path(tempfile.gettempdir()) / "nowwam_bddl" / digest
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / bddl_file.name
        path.write_text(text)
        return path


_EXAMPLE = """(define (problem LIBERO_Tabletop_Manipulation)
  (:domain robosuite)
  (:language put the bowl on the plate)
    (:regions
      (plate_region
          (:target main_table)
          (:ranges (
              (0.05 0.19 0.07 0.21)
            )
          )
      )
    )
  (:objects
    plate_1 - plate
  )
  (:init
    (On plate_1 main_table_plate_region)
  )
  (:goal (And (On plate_1 main_table_plate_region)))
)
"""
