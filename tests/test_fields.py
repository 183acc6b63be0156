"""Field builders, normalization, Laplace–Beltrami fields and the analytic sphere cases."""
import math

import pytest
import torch

from helpers import random_tangent_field
from torchflow import fields, meshes, operators


def test_gradient_of_linear_function_is_projected_constant(bumpy):
    a = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    expected = fields.project(bumpy, a.expand(bumpy.n_faces, 3).clone())
    torch.testing.assert_close(fields.gradient(bumpy, bumpy.vertices @ a), expected, rtol=0, atol=1e-12)


def test_rotate_and_project(bumpy):
    v = random_tangent_field(bumpy)
    Jv = fields.rotate(bumpy, v)
    assert float((Jv * v).sum(1).abs().max()) < 1e-13
    torch.testing.assert_close(fields.norm(bumpy, Jv), fields.norm(bumpy, v))
    tilted = v + 0.7 * bumpy.face_normals
    torch.testing.assert_close(fields.project(bumpy, tilted), v, rtol=0, atol=1e-13)


def test_from_vertex_vectors_and_from_function_are_tangent(bumpy):
    w = torch.randn(bumpy.n_vertices, 3, dtype=torch.float64)
    v = fields.from_vertex_vectors(bumpy, w)
    assert float((v * bumpy.face_normals).sum(1).abs().max()) < 1e-13
    u = fields.from_function(bumpy, lambda c: torch.stack([-c[:, 1], c[:, 0], 0 * c[:, 2]], 1))
    assert float((u * bumpy.face_normals).sum(1).abs().max()) < 1e-13
    # Averaging a constant vector at the corners gives that vector, projected.
    constant = fields.from_vertex_vectors(bumpy, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(bumpy.n_vertices, 3))
    torch.testing.assert_close(constant, fields.project(bumpy, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(bumpy.n_faces, 3).clone()))


def test_normalize_gives_unit_area_weighted_mean_norm(bumpy):
    v = 3.0 * random_tangent_field(bumpy)
    unit, beta = fields.normalize(bumpy, v)
    mean_norm = float((fields.norm(bumpy, unit) * bumpy.face_areas).sum() / bumpy.total_area)
    assert math.isclose(mean_norm, 1.0, rel_tol=1e-13)
    torch.testing.assert_close(unit * beta, v)


def test_normalize_on_a_region(bumpy):
    v = random_tangent_field(bumpy)
    region = bumpy.face_centroids[:, 2] > 0
    unit, _ = fields.normalize(bumpy, v, faces=region)
    mean_norm = float((fields.norm(bumpy, unit) * bumpy.face_areas)[region].sum() / bumpy.face_areas[region].sum())
    assert math.isclose(mean_norm, 1.0, rel_tol=1e-13)


def test_errors_name_the_problem(bumpy):
    with pytest.raises(ValueError, match="cannot normalize a zero field"):
        fields.normalize(bumpy, torch.zeros(bumpy.n_faces, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"shape \(\|V\|,\)"):
        fields.gradient(bumpy, torch.zeros(bumpy.n_faces, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"shape \(\|F\|, 3\)"):
        fields.rotate(bumpy, torch.zeros(bumpy.n_vertices, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"shape \(\|V\|, 3\)"):
        fields.from_vertex_vectors(bumpy, torch.zeros(bumpy.n_faces, 3, dtype=torch.float64))


def test_laplace_beltrami_spectrum_of_the_sphere():
    """Eigenvalues l(l+1) with multiplicity 2l+1: 0, 2 (×3), 6 (×5), 12 (×7)."""
    mesh = meshes.icosphere(4)
    values, vectors = fields.laplace_beltrami_eigenpairs(mesh, 15)
    expected = torch.tensor([0.0] + [2.0] * 3 + [6.0] * 5 + [12.0] * 7, dtype=torch.float64)
    torch.testing.assert_close(values, expected, rtol=2e-2, atol=1e-8)
    gram = vectors.T @ (mesh.vertex_areas.unsqueeze(1) * vectors)
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), rtol=0, atol=1e-8)


def test_random_lb_field_is_normalized_tangent_and_seeded():
    mesh = meshes.icosphere(3)
    v = fields.random_lb_field(mesh, k=20, seed=1)
    assert v.shape == (mesh.n_faces, 3)
    assert float((v * mesh.face_normals).sum(1).abs().max()) < 1e-12
    mean_norm = float((fields.norm(mesh, v) * mesh.face_areas).sum() / mesh.total_area)
    assert math.isclose(mean_norm, 1.0, rel_tol=1e-12)
    torch.testing.assert_close(fields.random_lb_field(mesh, k=20, seed=1), v, rtol=0, atol=0)
    assert float((fields.random_lb_field(mesh, k=20, seed=2) - v).abs().max()) > 0.1


def test_lb_field_is_linear_in_its_coefficients():
    mesh = meshes.icosphere(2)
    a, b = torch.rand(5, dtype=torch.float64), torch.rand(5, dtype=torch.float64)
    combined = fields.lb_field(mesh, 2 * a, 3 * b, normalized=False)
    separate = 2 * fields.lb_field(mesh, a, 0 * b, normalized=False) + 3 * fields.lb_field(mesh, 0 * a, b, normalized=False)
    torch.testing.assert_close(combined, separate)


@pytest.mark.parametrize("kind", ["gradient", "rotation"])
def test_exact_sphere_flows(kind):
    mesh = meshes.icosphere(2)
    case = fields.sphere.height_gradient(mesh) if kind == "gradient" else fields.sphere.height_rotation(mesh)
    points = mesh.vertices
    h = 1e-6
    flow = case.exact_flow(points, torch.tensor([0.0, h], dtype=torch.float64))
    torch.testing.assert_close(flow[0], points, rtol=0, atol=1e-14)
    torch.testing.assert_close(torch.linalg.vector_norm(case.exact_flow(points, torch.tensor([0.3])), dim=2), torch.ones(1, mesh.n_vertices, dtype=torch.float64))
    # The exact flow's velocity at t = 0 is β ∇Z (or β J∇Z) of the smooth sphere.
    e_z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    smooth_gradient = e_z - points[:, 2:3] * points
    expected = smooth_gradient if kind == "gradient" else torch.linalg.cross(points, smooth_gradient, dim=1)
    torch.testing.assert_close((flow[1] - flow[0]) / h, case.beta * expected, rtol=0, atol=1e-5)
    # β normalizes the smooth field: the mean of |∇Z| = sin θ over the sphere is π/4.
    assert math.isclose(case.beta, 4 / math.pi, rel_tol=2e-2)


def test_gradient_of_several_functions_matches_the_grad_operator(bumpy):
    functions = torch.randn(bumpy.n_vertices, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    expected = (operators.grad(bumpy) @ functions).view(bumpy.n_faces, 3, 4)
    torch.testing.assert_close(fields.gradient(bumpy, functions), expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(fields.gradient(bumpy, functions[:, 2]), expected[..., 2], rtol=0, atol=1e-12)


def test_eigenpairs_disk_cache_is_read_back_and_keyed_by_the_mesh(tmp_path, monkeypatch):
    from torchflow.fields import spectral

    mesh = meshes.icosphere(2)
    values, vectors = fields.laplace_beltrami_eigenpairs(mesh, 6, cache_dir=tmp_path)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 1 and files[0].endswith("-7.npz")
    # A new mesh object with the same arrays reads the file instead of solving.
    monkeypatch.setattr(spectral, "_solve_eigenpairs", lambda *args: pytest.fail("solved instead of reading the cache"))
    same = meshes.icosphere(2)
    cached_values, cached_vectors = fields.laplace_beltrami_eigenpairs(same, 4, cache_dir=tmp_path)
    torch.testing.assert_close(cached_values, values[:5], rtol=0, atol=0)
    torch.testing.assert_close(cached_vectors, vectors[:, :5], rtol=0, atol=0)
    # Moved vertices are another mesh: another key, so a solve is asked for.
    moved = same.with_vertices(same.vertices * 1.5)
    with pytest.raises(pytest.fail.Exception, match="solved instead"):
        fields.laplace_beltrami_eigenpairs(moved, 4, cache_dir=tmp_path)
    assert spectral.mesh_hash(moved) != spectral.mesh_hash(same)
