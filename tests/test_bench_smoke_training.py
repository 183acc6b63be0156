"""bench_training's smallest run must keep working (its numbers live in benchmarks/RESULTS.md)."""
from helpers import load_script


def test_bench_training_smallest_run(tmp_path):
    module = load_script("benchmarks/bench_training.py")
    out = tmp_path / "training.md"
    rows = module.main(["--quick", "--batches", "2", "--dtypes", "float64", "--repeats", "1", "--out", str(out)])
    assert {row["mode"] for row in rows} == {"loop", "block"}
    assert all(row["forward"] > 0 and row["backward"] > 0 for row in rows)
    assert "| float64 | 2 | 290 |" in out.read_text()
