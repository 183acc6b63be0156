"""The benchmarks' smallest runs: they must keep working (their numbers live in benchmarks/RESULTS.md)."""
import json
import platform

import pytest

from helpers import load_script


def load(name):
    return load_script(f"benchmarks/{name}.py")


def test_analytic_sphere_smallest_run(tmp_path):
    rows = load("analytic_sphere").main(["--levels", "2", "--repeats", "1", "--out", str(tmp_path)])
    assert rows[0]["n_vertices"] == 162 and rows[0]["grad Z"]["max"] < 2e-2
    assert (tmp_path / "analytic_sphere.png").stat().st_size > 0
    assert "| 162 |" in (tmp_path / "analytic_sphere.md").read_text()


def test_bench_operators_smallest_run():
    table = load("bench_operators").main(["--levels", "2", "--repeats", "1"])
    assert "| 162 |" in table


def test_bench_trace_smallest_run():
    table = load("bench_trace").main(["--quick", "--sections", "24", "9", "--seeds", "4", "--steps", "0.5"])
    assert "| torchflow.trace" in table and "| VTK surface streamlines" in table
    assert "| 0/4 |" in table  # the tracer slides along the circles instead of stopping


def test_bench_scale_smallest_run(tmp_path):
    rows = load("bench_scale").main(["--sizes", "642", "--repeats", "1", "--scipy-max", "642", "--no-render",
                                     "--order", "subdivision", "spatial", "--out", str(tmp_path)])
    assert [(row["n_vertices"], row["order"]) for row in rows] == [(642, "subdivision"), (642, "spatial")]
    assert rows[0]["scipy"] > 0 and rows[0]["renumbering"] is None and rows[1]["renumbering"] > 0
    assert set(rows[0]["seconds"]) >= {"validate", "exponential", "escape check", "saving"}
    table = (tmp_path / "bench_scale.md").read_text()
    assert "| 642 | subdivision | returned |" in table and "| 642 | spatial | returned |" in table
    assert "Host probe before each process" in table
    runs = json.loads((tmp_path / "bench_scale_runs.json").read_text())
    assert len(runs) == 2 and all(min(run["host_probe"].values()) > 0 for run in runs)
    assert set(runs[0]["host_probe"]) == {"fresh_fill", "reused_fill", "matmul"}
    assert all(run["page_faults"] > 0 and run["system_seconds"] >= 0 for run in runs)
    assert (tmp_path / "bench_scale.png").stat().st_size > 0


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="keep_freed_memory needs glibc")
def test_bench_scale_kept_memory_variant(tmp_path):
    rows = load("bench_scale").main(["--sizes", "642", "--repeats", "1", "--scipy-max", "0", "--no-render", "--no-save",
                                     "--memory", "default", "kept", "--out", str(tmp_path)])
    assert [row["memory"] for row in rows] == ["default", "kept"]
    assert "| 642 | subdivision | kept |" in (tmp_path / "bench_scale.md").read_text()


def test_bench_learning_quick(tmp_path):
    results = load("bench_learning").main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "bench_learning.md").stat().st_size > 0
    errors, _ = results["thesis"]
    trained, scheme = errors["icosphere 642"]
    assert scheme == "thesis" and trained < 0.9  # three steps already beat not moving
    assert abs(results["diffusion"][0]["icosphere 642"][0] - 1) < 0.05  # diffusion cannot transport


def test_bench_schemes_on_two_meshes():
    from helpers import shared_mesh_path

    shared_mesh_path("cow.obj")
    rows = load("bench_schemes").main(["--meshes", "cow.obj", "bunny.obj", "--repeats", "1"])
    assert rows["cow.obj"]["thesis"]["outside"] > 0 and rows["cow.obj"]["auto"]["ran"] == "stable"
    assert rows["cow.obj"]["stable"]["outside"] == 0 and rows["cow.obj"]["auto"]["outside"] == 0
    assert rows["bunny.obj"]["auto"]["ran"] == "thesis"
