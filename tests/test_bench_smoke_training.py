"""bench_training's smallest run must keep working (its numbers live in benchmarks/RESULTS.md)."""
import importlib.util
from pathlib import Path


def test_bench_training_smallest_run(tmp_path):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_training.py"
    spec = importlib.util.spec_from_file_location("bench_training", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "training.md"
    rows = module.main(["--quick", "--batches", "2", "--dtypes", "float64", "--repeats", "1", "--out", str(out)])
    assert {row["mode"] for row in rows} == {"loop", "block"}
    assert all(row["forward"] > 0 and row["backward"] > 0 for row in rows)
    assert "| float64 | 2 | 290 |" in out.read_text()
