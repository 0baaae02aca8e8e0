"""Reading the Markdown tables the benchmark scripts print (a helper module, not a conftest: a
test that imports ``conftest`` by name clashes with the other folders' conftest files)."""
import sys
from pathlib import Path

# The benchmark scripts live in benchmarks/ (not a package): importing this module makes them importable.
BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
if str(BENCHMARKS) not in sys.path:
    sys.path.insert(0, str(BENCHMARKS))


def table_rows(table: str, header_start: str) -> list[list[str]]:
    """Body rows (cells) of the Markdown table whose header line starts with ``header_start``."""
    lines = table.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows
