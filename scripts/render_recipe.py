"""Write docs/recipe.md from the RECIPE table in nowwam/training/recipe.py."""
from pathlib import Path

from nowwam.training.recipe import render_markdown

if __name__ == "__main__":
    path = Path(__file__).resolve().parents[1] / "docs" / "recipe.md"
    path.write_text(render_markdown())
    print(f"wrote {path}")
