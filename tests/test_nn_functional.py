"""torchflow.nn.functional.flow, the mesh-free Flow and MLPField: against dense exponentials, on any mesh."""
import math

import pytest
import torch

import torchflow
from torchflow import meshes
from torchflow.nn import Flow, MLPField, PotentialField
from torchflow.nn.functional import block_diagonal, flow

from helpers import DEVICES, random_tangent_field

# Meshes of 30-162 vertices: threads only add overhead.
pytestmark = pytest.mark.usefixtures("single_thread")


def dense_flow(mesh, v, features, times):
    """exp(s D_v) features by torch.linalg.matrix_exp of the dense D_v (the independent reference)."""
    D = torchflow.covariant_derivative(mesh, v).to_dense()
    return torch.stack([torch.linalg.matrix_exp(s * D) @ features for s in times])


def relative_error(out, ref):
    """Largest per-column error relative to that column's norm (a zero column must stay zero): (n, |V|, C) → float."""
    norms = torch.linalg.vector_norm(ref, dim=-2).clamp_min(torch.finfo(ref.dtype).tiny)
    return float((torch.linalg.vector_norm(out - ref, dim=-2) / norms).max().detach())


@pytest.fixture(scope="module")
def small():
    return [meshes.icosphere(1), meshes.torus(major_sections=12, minor_sections=6), meshes.grid(5, 4)]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("batch", ["loop", "block"])
def test_batch_of_fields_matches_dense_exponential(device, batch):
    mesh = meshes.icosphere(1, device=device)
    v = torch.stack([random_tangent_field(mesh.to(device="cpu"), seed=s) for s in range(3)]).to(device)
    features = torch.randn(3, mesh.n_vertices, 2, dtype=torch.float64).to(device)
    out = flow(mesh, v, features, t=0.3, n=4, batch=batch)
    assert out.shape == (3, 4, mesh.n_vertices, 2) and out.device.type == device
    times = torch.linspace(0, 0.3, 4, dtype=torch.float64, device=device)
    for b in range(3):
        assert relative_error(out[b], dense_flow(mesh, v[b], features[b], times)) < 1e-8


def test_list_of_meshes_block_meets_tol_per_mesh_at_different_scales(small):
    # Positions (and speeds) at scales 1e-3, 1e3 and 1 in one block system: each mesh keeps
    # its own relative accuracy (without the per-block column scaling, the small mesh's
    # error would be 1e-8 of the large one's coordinates).
    scales = (1e-3, 1e3, 1.0)
    scaled = [mesh.with_vertices(scale * mesh.vertices) for mesh, scale in zip(small, scales)]
    v = [scale * random_tangent_field(mesh, seed=i) for i, (mesh, scale) in enumerate(zip(scaled, scales))]
    times = torch.linspace(0, 0.2, 3, dtype=torch.float64)
    for batch in ("block", "loop"):
        outs = flow(scaled, v, times=times, batch=batch, scheme="thesis")  # random fields leave the box
        assert [tuple(o.shape) for o in outs] == [(3, m.n_vertices, 3) for m in scaled]
        for mesh, field, out in zip(scaled, v, outs):
            assert relative_error(out, dense_flow(mesh, field, mesh.vertices, times)) < 1e-8


def test_a_list_needs_n_with_t_so_that_every_mesh_has_the_same_samples(small):
    v = [random_tangent_field(mesh, seed=0) for mesh in small]
    with pytest.raises(ValueError, match="give n"):
        flow(small, v, t=0.05)
    for mesh, field, out in zip(small, v, flow(small, v, t=0.05, n=4)):
        assert out.shape[0] == 4
        times = torch.linspace(0, 0.05, 4, dtype=torch.float64)
        assert relative_error(out, dense_flow(mesh, field, mesh.vertices, times)) < 1e-8


def test_block_and_loop_gradients_agree(small):
    mesh = small[0]
    v = torch.stack([random_tangent_field(mesh, seed=s) for s in range(3)]).requires_grad_()
    features = torch.randn(3, mesh.n_vertices, 2, dtype=torch.float64, requires_grad=True)
    weights = torch.randn(3, 4, mesh.n_vertices, 2, dtype=torch.float64)
    grads = {}
    for batch in ("loop", "block"):
        out = flow(mesh, v, features, t=0.3, n=4, batch=batch, tol=1e-12)
        grads[batch] = torch.autograd.grad((weights * out).sum(), (v, features))
    for g_loop, g_block in zip(grads["loop"], grads["block"]):
        torch.testing.assert_close(g_block, g_loop, rtol=0, atol=1e-9 * float(g_loop.abs().max()))


def test_block_diagonal_matches_dense(small):
    matrices = [torchflow.covariant_derivative(mesh, random_tangent_field(mesh)) for mesh in small]
    dense = torch.block_diag(*[A.to_dense() for A in matrices])
    torch.testing.assert_close(block_diagonal(matrices).to_dense(), dense, rtol=0, atol=0)


def test_mesh_free_flow_equals_mesh_bound(small):
    mesh = small[1]
    v = random_tangent_field(mesh, seed=1)
    bound, free = Flow(mesh, 0.1, 4), Flow(t=0.1, n=4)
    torch.testing.assert_close(free(mesh, v), bound(v), rtol=0, atol=0)
    assert Flow(times=[0.0, 0.05, 0.1])(mesh, v).shape == (3, mesh.n_vertices, 3)
    with pytest.raises(ValueError, match="give n"):  # no default n per mesh in a layer
        Flow(t=0.05)
    assert "mesh-free" in repr(free)


def test_import_torchflow_exposes_nn():
    assert torchflow.nn.Flow is Flow
    assert torchflow.nn.functional.flow is flow


def test_bad_input_names_the_argument(small):
    mesh = small[0]
    v = random_tangent_field(mesh)
    with pytest.raises(ValueError, match="v is an empty batch"):
        flow(mesh, v[:0].reshape(0, mesh.n_faces, 3), t=0.1, n=3)
    with pytest.raises(ValueError, match="v is an empty batch"):
        Flow(mesh, 0.1, 3)(torch.zeros(0, mesh.n_faces, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="v has dtype torch.float32 but the mesh is torch.float64"):
        Flow(mesh, 0.1, 3)(v.float())
    with pytest.raises(TypeError, match="features has dtype torch.float32"):
        flow(mesh, v, mesh.vertices.float(), t=0.1, n=3)
    with pytest.raises(ValueError, match="t must be finite, got inf"):
        Flow(mesh, math.inf)
    with pytest.raises(ValueError, match="t must be finite, got inf"):
        Flow(t=math.inf)
    with pytest.raises(ValueError, match="t must be finite, got nan"):
        flow(mesh, v, t=float("nan"))
    with pytest.raises(ValueError, match="times must be finite"):
        Flow(times=[0.0, math.inf])
    with pytest.raises(ValueError, match="n must be at least 2"):
        flow(mesh, v, t=0.1, n=1)
    with pytest.raises(TypeError, match="mesh must be a torchflow.TriMesh or None"):
        Flow(0.1)
    with pytest.raises(TypeError, match="mesh must be a torchflow.TriMesh or a list"):
        flow("bunny.obj", v, t=0.1)
    with pytest.raises(ValueError, match="batch must be one of"):
        flow(mesh, v, t=0.1, batch="fast")
    with pytest.raises(ValueError, match="mesh is an empty list"):
        flow([], [], t=0.1)
    with pytest.raises(ValueError, match="v must be a list of as many fields"):
        flow(small, [v], t=0.1)


def test_potential_field_normalized_default_start_is_finite_and_unit(small):
    for mesh in small:
        torch.manual_seed(0)
        v = PotentialField(mesh, normalized=True)().detach()
        assert bool(torch.isfinite(v).all())
        mean_norm = float((v.norm(dim=1) * mesh.face_areas).sum() / mesh.total_area)
        assert math.isclose(mean_norm, 1.0, rel_tol=1e-12)
    zero = torch.zeros(small[0].n_vertices, dtype=torch.float64)
    with pytest.raises(ValueError, match="the field is zero on every face"):
        PotentialField(small[0], normalized=True, f=zero, g=zero)()
    # Not normalized: zero potentials (the identity flow) stay the default.
    assert float(PotentialField(small[0])().detach().abs().max()) == 0.0


@pytest.mark.parametrize("device", DEVICES)
def test_mlp_field_is_tangent_and_scale_equivariant_on_any_mesh(device, small):
    torch.manual_seed(0)
    network = MLPField(vertex_features=2, hidden=(8, 8)).to(device)
    for mesh in small:
        mesh = mesh.to(device=device)
        h = torch.randn(mesh.n_vertices, 2, dtype=torch.float64, device=device)
        v = network(mesh, h).detach()
        assert v.shape == (mesh.n_faces, 3)
        assert float((v * mesh.face_normals).sum(1).abs().max()) < 1e-12 * float(v.abs().max())
        # Scaled by 3 and moved: the same inputs, so the field scales by 3 (a rotation stays a rotation).
        moved = mesh.with_vertices(3.0 * mesh.vertices + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64, device=device))
        torch.testing.assert_close(network(moved, h).detach(), 3.0 * v, rtol=1e-10, atol=1e-12)
    fields_list = network([m.to(device=device) for m in small], [torch.zeros(m.n_vertices, 2, dtype=torch.float64, device=device) for m in small])
    assert [tuple(f.shape) for f in fields_list] == [(m.n_faces, 3) for m in small]


def test_mlp_field_gradients_reach_the_weights_through_the_flow(small):
    torch.manual_seed(0)
    network = MLPField(hidden=(8,), normalized=True)
    outs = Flow(t=0.2, n=3)(small, network(small))
    sum(o.square().sum() for o in outs).backward()
    assert all(p.grad is not None and bool(torch.isfinite(p.grad).all()) and float(p.grad.abs().max()) > 0 for p in network.parameters())


def test_mlp_field_bad_input(small):
    network = MLPField(vertex_features=1)
    with pytest.raises(ValueError, match="takes vertex_features of shape"):
        network(small[0])
    with pytest.raises(ValueError, match="vertex_features must have shape"):
        network(small[0], torch.zeros(3, 1, dtype=torch.float64))
    with pytest.raises(TypeError, match="mesh is torch.float32 but the network is torch.float64"):
        network(small[0].to(dtype=torch.float32), torch.zeros(small[0].n_vertices, 1))
    with pytest.raises(ValueError, match="takes no vertex features"):
        MLPField()(small[0], torch.zeros(small[0].n_vertices, 1, dtype=torch.float64))


def test_float32_flow_of_mlp_field_agrees_with_float64(small):
    torch.manual_seed(0)
    network = MLPField(hidden=(8,))
    mesh = small[0]
    out64 = Flow(t=0.2, n=3)(mesh, network(mesh))
    network32, mesh32 = network.float(), mesh.to(dtype=torch.float32)
    out32 = Flow(t=0.2, n=3)(mesh32, network32(mesh32))
    assert out32.dtype == torch.float32
    assert relative_error(out32.double(), out64) < 2e-5
