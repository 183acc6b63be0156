"""Smoke tests of the chapter-6 experiment scripts: each runs its smallest version and writes its outputs."""

import importlib.util

import pytest
import torch

from helpers import SHARED_MESHES, load_script
from torchflow import meshes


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
    "locality_causes": (["--vertices", "4", "--k", "5", "--top", "2"], [], ["bunny.obj"], ["gdist"]),
    "tracing_picture": (["--seeds", "20", "--k", "5", "--zoom", "0.1"], ["tracing_picture.png"], ["teddy.off"], []),
    "irregular_mesh": (["--subdivisions", "2", "--k", "5"], ["irregular_mesh.png"], [], []),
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


def test_locality_extent_is_the_furthest_distance_a_line_reaches():
    locality = load("locality")
    grid = meshes.grid(10, 10)  # [-0.5, 0.5]², vertices 0.1 apart
    centre = int(grid.vertices.norm(dim=1).argmin())
    distances = (grid.vertices - grid.vertices[centre]).norm(dim=1).unsqueeze(0)
    # One line along x, a little above the plane: projected onto it, the furthest sample is 0.3 away.
    x = torch.tensor([0.0, 0.1, 0.25, 0.3, 0.2], dtype=grid.dtype)
    line = torch.stack([x, torch.zeros_like(x), torch.full_like(x, 0.01)], 1)
    extent = locality.extents(grid, grid.to_trimesh(), line.view(1, -1, 1, 3), distances)
    assert extent.shape == (1,)
    assert abs(float(extent) - 0.3) < 1e-9
    # A sample on a face with a corner beyond the propagation is beyond it too.
    far = distances.clone()
    far[0, (grid.vertices[:, 0] > 0.25) & (grid.vertices[:, 1].abs() < 0.15)] = torch.inf
    assert torch.isinf(locality.extents(grid, grid.to_trimesh(), line.view(1, -1, 1, 3), far)).all()


def test_locality_batches_are_far_apart_in_space():
    locality = load("locality")
    points = torch.tensor([[0.0, 0, 0], [0.5, 0, 0], [1.2, 0, 0], [2.5, 0, 0], [0.1, 0, 0]], dtype=torch.float64)
    groups = locality.batches(points, 1.0)
    assert sorted(i for group in groups for i in group) == list(range(len(points)))
    for group in groups:
        gaps = torch.cdist(points[group], points[group])
        assert (gaps[~torch.eye(len(group), dtype=torch.bool)] >= 1.0).all()
    assert groups[0] == [0, 2, 3]


@pytest.mark.skipif(importlib.util.find_spec("gdist") is None, reason="needs the optional package gdist")
def test_locality_errors_in_units_of_r_M_do_not_depend_on_the_mesh_scale():
    """Theorem 4.1 with the experiment's normalizations: scaling the mesh scales the flowlines."""
    import numpy as np

    locality = load("locality")
    sphere = meshes.icosphere(3)
    # A bumpy sphere: on a symmetric mesh eigenvalues are multiple and an eigenvector's largest
    # entries tie, so the eigenvectors (and their signs, hence the fields) follow rounding.
    bumps = 1 + 0.1 * torch.rand(sphere.n_vertices, 1, generator=torch.Generator().manual_seed(0), dtype=sphere.dtype)
    bumpy = sphere.with_vertices(sphere.vertices * bumps)
    centres = torch.tensor([0, 400])
    results = []
    for scale in (1.0, 3.0):
        mesh = bumpy.with_vertices(scale * bumpy.vertices)
        results.append(locality.locality_errors(mesh, centres, 5, np.random.default_rng(1), "exact"))
    (errors, reach, *_), (scaled_errors, scaled_reach, *_) = results
    assert (errors > 1e-12).all()
    assert torch.allclose(scaled_errors, errors, rtol=1e-6, atol=1e-12)
    assert torch.allclose(scaled_reach, reach, rtol=1e-6)


def test_locality_fields_agreeing_further_out_change_no_draw():
    """agree = d is the experiment itself; a wider agreement keeps the centres' v_in (same speeds)."""
    import numpy as np

    locality = load("locality")
    sphere = meshes.icosphere(3)
    centres = torch.tensor([0, 400])
    plain = locality.locality_errors(sphere, centres, 5, np.random.default_rng(1), "exact")
    same = locality.locality_errors(sphere, centres, 5, np.random.default_rng(1), "exact", agree=locality.RADIUS)
    wide = locality.locality_errors(sphere, centres, 5, np.random.default_rng(1), "exact", agree=locality.REACH)
    assert torch.equal(plain[0], same[0])
    assert torch.equal(plain[5], wide[5])
    assert not torch.equal(plain[0], wide[0])


def test_squeezed_sphere_keeps_the_sphere_and_grades_the_edges():
    irregular = load("irregular_mesh")
    sphere = meshes.icosphere(3)
    assert torch.allclose(irregular.squeezed_sphere(3, 1.0).vertices, sphere.vertices, atol=1e-12)
    squeezed = irregular.squeezed_sphere(3, 3.0)
    assert torch.allclose(squeezed.vertices.norm(dim=1), torch.ones(sphere.n_vertices, dtype=sphere.dtype))
    z = squeezed.vertices[squeezed.faces].mean(1)[:, 2]
    corners = squeezed.vertices[squeezed.faces]
    edge = (corners - corners.roll(1, dims=1)).norm(dim=2).mean(1)
    # The conformal factor 2 s / (1 + z + s² (1 − z)) (from the south pole's projection) is 1/s at
    # the north pole and s at the south: the edges shrink by about s² from south to north.
    north, south = edge[z > 0.9].mean(), edge[z < -0.9].mean()
    assert 6.0 < float(south / north) < 12.0


def test_locality_mesh_statistics_table(tmp_path):
    if not (SHARED_MESHES / "bunny.obj").is_file():
        pytest.skip(f"needs bunny.obj from {SHARED_MESHES}, which is absent")
    rows = load("locality_causes").main(["--mesh-stats", "--meshes", "bunny", "--k", "5", "--out", str(tmp_path)])
    (name, n_vertices, eigenvalue, *_), = rows
    assert (name, n_vertices) == ("bunny", 3301)
    # Weyl's law, λ_k ≈ 4π k / area = k / r_M²: the bunny's 5th is of that order.
    assert 2.0 < float(eigenvalue) < 12.0
    assert "|---|" in (tmp_path / "locality_meshes.md").read_text()
