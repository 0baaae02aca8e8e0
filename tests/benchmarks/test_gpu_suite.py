"""The GPU suite runs on a CPU at the tiny shape (CI smoke) and writes its tables to a file."""
from bench_tables import table_rows  # first: puts benchmarks/ on sys.path
import gpu_suite

from nowwam.modules.precision import PRECISIONS


def test_gpu_suite_cpu_smoke(tmp_path):
    out = tmp_path / "suite.md"
    gpu_suite.main(["--shape", "tiny", "--device", "cpu", "--batches", "1", "--repeats", "1", "--no-compile",
                    "--out", str(out)])
    text = out.read_text()
    assert [r[0] for r in table_rows(text, "| variant")] == ["nowwam", "future"]
    floor = table_rows(text, "| batch")[0]
    assert float(floor[3]) > 0 and floor[5].endswith("x")
    assert [r[0] for r in table_rows(text, "| actor")] == ["eager", "eager bf16 autocast"]
    precision = table_rows(text, "| precision")
    assert [r[0] for r in precision] == list(PRECISIONS)
    assert float(precision[0][4]) == 0 and all(0 < float(r[4]) < 0.1 for r in precision[1:])
