import numpy as np
import pytest
import torch

from torchflow import TriMesh, meshes
from torchflow.geodesic import heat_geodesic


@pytest.fixture(scope="module")
def sphere():
    return meshes.icosphere(4)


def test_sphere_distance_is_the_polar_angle(sphere):
    pole = int(sphere.vertices[:, 2].argmax())
    unit = sphere.vertices / sphere.vertices.norm(dim=1, keepdim=True)
    exact = torch.arccos((unit @ unit[pole]).clamp(-1, 1))
    distance = heat_geodesic(sphere, pole)
    assert distance.shape == (sphere.n_vertices,)
    assert distance[pole] == 0
    assert (distance - exact).abs().max() < 0.05
    # Monotone-ish: sorted by the exact distance, the computed one hardly ever goes back.
    ordered = distance[exact.argsort()]
    assert (ordered.diff() < -0.02).sum() == 0


def test_flat_grid_distance_is_euclidean():
    grid = meshes.grid(30, 30)
    centre = 15 * 31 + 15
    exact = (grid.vertices - grid.vertices[centre]).norm(dim=1)
    distance = heat_geodesic(grid, [centre])
    assert distance[centre] == 0
    assert (distance - exact).abs().max() < 0.05 * exact.max()
    assert np.corrcoef(distance.numpy(), exact.numpy())[0, 1] > 0.995  # Neumann boundary conditions bend it near the edges


def test_cached_solver_serves_other_sources_and_scale(sphere):
    first = heat_geodesic(sphere, 0)
    again = heat_geodesic(sphere, 0)
    assert torch.equal(first, again)
    scaled = TriMesh(2.0 * sphere.vertices, sphere.faces)
    assert torch.allclose(heat_geodesic(scaled, 0), 2.0 * first, rtol=1e-6, atol=1e-9)


def test_component_without_source_is_infinite():
    a, b = meshes.icosphere(2), meshes.icosphere(2)
    vertices = torch.cat([a.vertices, b.vertices + 3.0])
    faces = torch.cat([a.faces, b.faces + a.n_vertices])
    distance = heat_geodesic(TriMesh(vertices, faces), 0)
    assert torch.isfinite(distance[: a.n_vertices]).all()
    assert torch.isinf(distance[a.n_vertices :]).all()


def test_rejects_bad_sources(sphere):
    with pytest.raises(ValueError):
        heat_geodesic(sphere, [])
    with pytest.raises(ValueError):
        heat_geodesic(sphere, sphere.n_vertices)
