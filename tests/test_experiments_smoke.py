"""Smoke tests of the chapter-6 experiment scripts: each runs its smallest version and writes its outputs."""

import importlib.util

import pytest

from helpers import SHARED_MESHES, load_script


# name -> (extra arguments that make the run smaller still, outputs, shared meshes it needs,
#          optional packages it needs)
CASES = {
    "tracing_comparison": (["--levels", "0", "--seeds", "50", "--k", "5"], ["tracing_comparison.png"], ["teddy.off"], []),
    "surface_distance": (
        ["--cylinders", "2", "--teddy-levels", "0", "--teddy-samples", "50"],
        ["surface_distance_cylinder.png", "surface_distance_teddy.png"],
        ["teddy.off"],
        [],
    ),
    "locality": (["--vertices", "3", "--k", "5"], ["locality.png", "locality_extent.png"], ["bunny.obj"], ["gdist"]),
    "geodesic_comparison": (["--vertices", "3"], [], ["bunny.obj"], ["gdist", "potpourri3d"]),
    "locality_pictures": (["--flowlines", "2", "--k", "5"], ["locality_bunny_0.png"], ["bunny.obj"], ["gdist"]),
    "singularities": (["--cells", "8"], ["singularities.png", "singularity_saddle.png"], [], []),
    "timings": (["--levels", "2", "3"], ["timings.png"], ["bunny.obj", "spot.obj"], []),
}


def load(name):
    return load_script(f"benchmarks/experiments/{name}.py")


@pytest.mark.parametrize("name", sorted(CASES))
def test_experiment_quick_run_writes_plot_and_table(name, tmp_path):
    extra, outputs, needed, modules = CASES[name]
    missing = [mesh for mesh in needed if not (SHARED_MESHES / mesh).is_file()]
    if missing:
        pytest.skip(f"needs {', '.join(missing)} from {SHARED_MESHES}, which is absent")
    absent = [module for module in modules if importlib.util.find_spec(module) is None]
    if absent:
        pytest.skip(f"needs the optional package(s) {', '.join(absent)}")
    rows = load(name).main(["--quick", "--out", str(tmp_path)] + extra)
    assert rows
    for output in outputs:
        assert (tmp_path / output).stat().st_size > 0
    table = (tmp_path / f"{name}.md").read_text()
    assert "|---|" in table
