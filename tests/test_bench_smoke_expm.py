"""Smoke test: the expm benchmark runs end to end on a tiny mesh and writes its outputs."""
import pytest

from helpers import load_script


def test_bench_expm_quick(tmp_path):
    pytest.importorskip("matplotlib")
    bench = load_script("benchmarks/bench_expm.py")
    rows = bench.main(["--quick", "--dtypes", "float64", "--out", str(tmp_path)])
    methods = {row["method"].split()[0] for row in rows}
    assert {"krylov", "taylor", "dopri5", "rk4", "scipy"} <= methods
    krylov = next(row for row in rows if row["method"].startswith("krylov"))
    assert krylov["error"] < 1e-4 and krylov["products"] > 0
    assert (tmp_path / "bench_expm.md").read_text().count("| icosphere 642 |") == len(rows)
    assert (tmp_path / "bench_expm.png").stat().st_size > 0
