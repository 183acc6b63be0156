import importlib.util

import numpy as np
import pytest
import torch

from helpers import SHARED_MESHES
from torchflow import TriMesh, meshes
from torchflow.geodesic import METHODS, geodesic_distance


def needs(method, *values):
    """``(method, *values)`` as a pytest parameter, skipped when the method's package is missing."""
    module = {"robust": "potpourri3d", "exact": "gdist"}.get(method)
    missing = module is not None and importlib.util.find_spec(module) is None
    return pytest.param(method, *values, marks=pytest.mark.skipif(missing, reason=f"method={method!r} needs {module}"))


ALL = [needs(method) for method in METHODS]


@pytest.fixture(scope="module")
def sphere():
    return meshes.icosphere(4)


def sliver_strip(eps, n=20, rows=40):
    """A flat strip of rows ``eps`` apart, every other row shifted by half a cell: triangles
    with an angle near 180° (negative cotangent weights) once ``eps`` is small against 1/n."""
    points = [[(i + 0.5 * (j % 2)) / n, j * eps, 0.0] for j in range(rows) for i in range(n + 1)]

    def vertex(i, j):
        return j * (n + 1) + i

    faces = []
    for j in range(rows - 1):
        for i in range(n):
            if j % 2 == 0:
                faces += [[vertex(i, j), vertex(i + 1, j), vertex(i, j + 1)],
                          [vertex(i + 1, j), vertex(i + 1, j + 1), vertex(i, j + 1)]]
            else:
                faces += [[vertex(i, j), vertex(i + 1, j), vertex(i + 1, j + 1)],
                          [vertex(i, j), vertex(i + 1, j + 1), vertex(i, j + 1)]]
    return TriMesh(torch.tensor(points, dtype=torch.float64), torch.tensor(faces))


@pytest.mark.parametrize("method, tolerance", [needs("heat", 0.05), needs("robust", 0.05), needs("exact", 0.005)])
def test_sphere_distance_is_the_polar_angle(sphere, method, tolerance):
    pole = int(sphere.vertices[:, 2].argmax())
    unit = sphere.vertices / sphere.vertices.norm(dim=1, keepdim=True)
    exact = torch.arccos((unit @ unit[pole]).clamp(-1, 1))
    distance = geodesic_distance(sphere, pole, method=method)
    assert distance.shape == (sphere.n_vertices,)
    assert distance.dtype == sphere.dtype
    assert distance[pole] == 0
    assert (distance - exact).abs().max() < tolerance
    # Monotone-ish: sorted by the exact distance, the computed one hardly ever goes back.
    ordered = distance[exact.argsort()]
    assert (ordered.diff() < -0.02).sum() == 0


@pytest.mark.parametrize("method", [needs("heat"), needs("robust")])
def test_flat_grid_distance_is_euclidean(method):
    grid = meshes.grid(30, 30)
    centre = 15 * 31 + 15
    exact = (grid.vertices - grid.vertices[centre]).norm(dim=1)
    distance = geodesic_distance(grid, [centre], method=method)
    assert distance[centre] == 0
    assert (distance - exact).abs().max() < 0.05 * exact.max()
    assert np.corrcoef(distance.numpy(), exact.numpy())[0, 1] > 0.995  # Neumann boundary conditions bend it near the edges


@pytest.mark.parametrize("method", ALL)
def test_distance_from_several_sources_is_the_nearest(method):
    # A planar convex domain: the geodesic from a set is the straight line to its nearest member.
    grid = meshes.grid(20, 20)
    sources = [0, 440]
    exact = torch.cdist(grid.vertices, grid.vertices[sources]).min(1).values
    distance = geodesic_distance(grid, sources, method=method)
    assert distance[sources].abs().max() < 1e-9
    tolerance = 1e-12 if method == "exact" else 0.08 * exact.max()
    assert (distance - exact).abs().max() < tolerance


@pytest.mark.skipif(importlib.util.find_spec("gdist") is None, reason="method='exact' needs tvb-gdist")
def test_exact_on_a_plane_is_the_straight_line_and_stops_at_max_distance():
    strip = sliver_strip(0.005)
    centre = int((strip.vertices - strip.vertices.mean(0)).norm(dim=1).argmin())
    straight = (strip.vertices - strip.vertices[centre]).norm(dim=1)
    assert torch.allclose(geodesic_distance(strip, centre, method="exact"), straight, rtol=0, atol=1e-12)
    near = geodesic_distance(strip, centre, method="exact", max_distance=0.2)
    inside, outside = straight < 0.2 - 1e-9, straight > 0.2 + 1e-9
    assert torch.allclose(near[inside], straight[inside], rtol=0, atol=1e-12)
    assert torch.isinf(near[outside]).all()


@pytest.mark.skipif(importlib.util.find_spec("potpourri3d") is None, reason="method='robust' needs potpourri3d")
def test_robust_method_survives_slivers_where_the_plain_one_fails():
    # Planar, so the true distance is the straight line. Measured: plain heat is off by 0.56,
    # the intrinsic-Delaunay heat method by 0.015 (the strip is 1 wide).
    strip = sliver_strip(0.005)
    centre = int((strip.vertices - strip.vertices.mean(0)).norm(dim=1).argmin())
    straight = (strip.vertices - strip.vertices[centre]).norm(dim=1)
    plain = (geodesic_distance(strip, centre, method="heat") - straight).abs().max()
    robust = (geodesic_distance(strip, centre, method="robust") - straight).abs().max()
    assert robust < 0.03
    assert plain > 10 * robust


@pytest.mark.skipif(
    importlib.util.find_spec("gdist") is None or importlib.util.find_spec("potpourri3d") is None,
    reason="needs tvb-gdist and potpourri3d",
)
def test_robust_beats_plain_on_the_frogs_slivers():
    path = SHARED_MESHES / "frog.obj"
    if not path.is_file():
        pytest.skip(f"needs {path}, which is absent")
    import warnings

    from torchflow import MeshWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MeshWarning)
        frog = TriMesh.load(path)
    # Vertex 581: the plain heat method's distance there goes negative within 0.6 r_M
    # (benchmarks/experiments/geodesic_comparison.py).
    radius = 0.6 * frog.characteristic_length
    exact = geodesic_distance(frog, 581, method="exact", max_distance=radius)
    near = torch.isfinite(exact)
    plain = (geodesic_distance(frog, 581, method="heat") - exact)[near].abs().max()
    robust = (geodesic_distance(frog, 581, method="robust") - exact)[near].abs().max()
    assert robust < plain / 2


def test_cached_solver_serves_other_sources_and_scale(sphere):
    first = geodesic_distance(sphere, 0, method="heat")
    again = geodesic_distance(sphere, 0, method="heat")
    assert torch.equal(first, again)
    assert "heat_geodesic" in sphere.cache
    sphere.cache.clear("heat_geodesic")
    assert torch.equal(geodesic_distance(sphere, 0, method="heat"), first)
    scaled = TriMesh(2.0 * sphere.vertices, sphere.faces)
    assert torch.allclose(geodesic_distance(scaled, 0, method="heat"), 2.0 * first, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("method", ALL)
def test_component_without_source_is_infinite(method):
    a, b = meshes.icosphere(2), meshes.icosphere(2)
    vertices = torch.cat([a.vertices, b.vertices + 3.0])
    faces = torch.cat([a.faces, b.faces + a.n_vertices])
    mesh = TriMesh(vertices, faces)
    distance = geodesic_distance(mesh, 0, method=method)
    assert torch.isfinite(distance[: a.n_vertices]).all()
    assert torch.isinf(distance[a.n_vertices :]).all()
    # A source on each component: each component's distance is its own sphere's.
    both = geodesic_distance(mesh, [0, a.n_vertices], method=method)
    assert torch.allclose(both[: a.n_vertices], both[a.n_vertices :], atol=1e-9)
    assert torch.allclose(both[: a.n_vertices], distance[: a.n_vertices], atol=1e-9)


@pytest.mark.parametrize("method", ALL)
def test_unreferenced_vertex_is_infinite(sphere, method):
    vertices = torch.cat([sphere.vertices, torch.tensor([[5.0, 0.0, 0.0]], dtype=sphere.dtype)])
    mesh = TriMesh(vertices, sphere.faces)
    distance = geodesic_distance(mesh, 0, method=method)
    assert torch.isinf(distance[-1])
    assert torch.allclose(distance[:-1], geodesic_distance(sphere, 0, method=method), atol=1e-9)
    with pytest.raises(ValueError, match="used by some face"):
        geodesic_distance(mesh, sphere.n_vertices, method=method)


def test_rejects_bad_arguments(sphere):
    with pytest.raises(ValueError, match="non-empty"):
        geodesic_distance(sphere, [])
    with pytest.raises(ValueError, match="non-empty"):
        geodesic_distance(sphere, sphere.n_vertices)
    with pytest.raises(ValueError, match="method must be one of"):
        geodesic_distance(sphere, 0, method="fast")
    with pytest.raises(ValueError, match="heat time"):
        geodesic_distance(sphere, 0, method="robust", t=0.1)
    with pytest.raises(ValueError, match="max_distance"):
        geodesic_distance(sphere, 0, method="heat", max_distance=0.1)
    with pytest.raises(ValueError, match="positive"):
        geodesic_distance(sphere, 0, method="heat", t=-1.0)
