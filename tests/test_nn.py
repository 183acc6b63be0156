"""nn.Modules: shapes, batches, dtypes, agreement with the functional API, gradients."""
import copy
import math

import pytest
import torch

from helpers import load_script
from torchflow import fields, flowlines, meshes
from torchflow.nn import FaceField, Flow, PotentialField, SpectralField


@pytest.fixture(scope="module")
def sphere():
    return meshes.icosphere(2)


def test_flow_of_positions_equals_flowlines(sphere):
    v = fields.random_lb_field(sphere, k=10, seed=0)
    layer = Flow(sphere, 0.1, 6, tol=1e-12)
    torch.testing.assert_close(layer(v), flowlines(sphere, v, 0.1, 6, tol=1e-12).points, rtol=0, atol=1e-12)


def test_flow_transports_features_and_batches(sphere):
    v = torch.stack([fields.random_lb_field(sphere, k=10, seed=s) for s in range(3)])
    features = torch.randn(3, sphere.n_vertices, 5, dtype=torch.float64)
    layer = Flow(sphere, 0.2, 4)
    out = layer(v, features)
    assert out.shape == (3, 4, sphere.n_vertices, 5)
    for b in range(3):
        torch.testing.assert_close(out[b], layer(v[b], features[b]))
    # Constants are transported unchanged (D_v 1 = 0).
    ones = torch.ones(sphere.n_vertices, 1, dtype=torch.float64)
    torch.testing.assert_close(layer(v[0], ones), ones.expand(4, -1, -1), rtol=0, atol=1e-12)


def test_flow_needs_n_with_t_and_runs_in_float32(sphere):
    t = 0.1 * sphere.characteristic_length
    with pytest.raises(ValueError, match="give n"):
        Flow(sphere, t)
    with pytest.raises(ValueError, match="give n"):
        Flow(t=t)
    mesh32 = sphere.to(dtype=torch.float32)
    v = fields.random_lb_field(sphere, k=10, seed=0)
    out32 = Flow(mesh32, 0.1, 4)(v.float())
    assert out32.dtype == torch.float32
    out64 = Flow(sphere, 0.1, 4)(v)
    # expm_multiply's float32 contract: per column, error ≤ tol (1e-5) × the column's norm.
    relative = torch.linalg.vector_norm(out32.double() - out64, dim=1) / torch.linalg.vector_norm(out64, dim=1)
    assert relative.max() <= 2e-5
    layer = Flow(sphere, 0.1, 4).float()
    assert layer(v.float()).dtype == torch.float32


def test_flow_shape_errors(sphere):
    layer = Flow(sphere, 0.1, 3)
    with pytest.raises(ValueError, match=r"v must have shape \(\|F\|, 3\) or \(B, \|F\|, 3\)"):
        layer(torch.zeros(sphere.n_vertices, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="features must have shape"):
        layer(torch.zeros(sphere.n_faces, 3, dtype=torch.float64), torch.zeros(7, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="give the flow time t or explicit times"):
        Flow(sphere)
    with pytest.raises(ValueError, match="either t .* or times"):
        Flow(sphere, 0.1, times=[0.0, 0.1])


def test_face_field_is_tangent_and_normalized(sphere):
    module = FaceField(sphere, normalized=True)
    v = module().detach()
    assert v.shape == (sphere.n_faces, 3)
    assert float((v * sphere.face_normals).sum(1).abs().max()) < 1e-12
    mean_norm = float((v.norm(dim=1) * sphere.face_areas).sum() / sphere.total_area)
    assert math.isclose(mean_norm, 1.0, rel_tol=1e-12)


def test_potential_field_matches_functional_builders(sphere):
    module = PotentialField(sphere)
    with torch.no_grad():
        module.f.copy_(sphere.vertices[:, 0] ** 2)
        module.g.copy_(sphere.vertices[:, 2])
    expected = fields.gradient(sphere, sphere.vertices[:, 0] ** 2) + fields.rotate(sphere, fields.gradient(sphere, sphere.vertices[:, 2]))
    torch.testing.assert_close(module(), expected, rtol=0, atol=1e-12)


def test_spectral_field_matches_lb_field(sphere):
    alpha, beta = torch.rand(8, dtype=torch.float64) - 0.5, torch.rand(8, dtype=torch.float64) - 0.5
    module = SpectralField(sphere, 8, alpha=alpha, beta=beta)
    torch.testing.assert_close(module(), fields.lb_field(sphere, alpha, beta), rtol=0, atol=1e-12)


def test_modules_move_with_dtype(sphere):
    module = SpectralField(sphere, 5).float()
    assert module().dtype == torch.float32
    assert module.eigen_gradients.dtype == torch.float32


@pytest.mark.parametrize("make_field", ["spectral", "potential", "face"])
def test_flow_backward_through_field_modules_float32_matches_float64(sphere, make_field):
    torch.manual_seed(0)
    if make_field == "spectral":
        fields64 = [SpectralField(sphere, 6) for _ in range(2)]
    elif make_field == "potential":
        fields64 = [PotentialField(sphere, normalized=True) for _ in range(2)]
        for module in fields64:
            with torch.no_grad():
                module.f.normal_()
                module.g.normal_()
    else:
        fields64 = [FaceField(sphere, 0.1 * torch.randn(sphere.n_faces, 3, dtype=torch.float64), normalized=True) for _ in range(2)]
    features64 = torch.randn(2, sphere.n_vertices, 2, dtype=torch.float64)
    weights64 = torch.randn(2, 4, sphere.n_vertices, 2, dtype=torch.float64)

    def gradients(dtype):
        # The float32 copies share the float64 modules' eigenbasis and initial values.
        modules = [copy.deepcopy(module).to(dtype) for module in fields64]
        features = features64.to(dtype).requires_grad_()
        out = Flow(sphere, 0.2, 4).to(dtype)(torch.stack([module() for module in modules]), features)
        assert out.shape == (2, 4, sphere.n_vertices, 2) and out.dtype == dtype
        (weights64.to(dtype) * out).sum().backward()
        grads = [p.grad for module in modules for p in module.parameters()] + [features.grad]
        assert all(g is not None and g.dtype == dtype and bool(torch.isfinite(g).all()) for g in grads)
        return grads

    for g32, g64 in zip(gradients(torch.float32), gradients(torch.float64)):
        torch.testing.assert_close(g32.double(), g64, rtol=0, atol=2e-3 * float(g64.abs().max()))


def test_learn_field_example_runs_quick(tmp_path):
    example = load_script("examples/learn_field.py")
    error = example.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "learn_field.png").is_file()
    assert error < 1e-2
