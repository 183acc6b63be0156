"""Gradients an ML pipeline relies on: through the vertex positions (r_M included) and through a
learnable flow time, against central differences (torch.autograd.gradcheck)."""
import pytest
import torch
from torch import nn

from torchflow import TriMesh, meshes
from torchflow.nn import Flow, MLPField
from torchflow.nn.functional import flow

TIGHT = 1e-12


@pytest.fixture(scope="module")
def sphere():
    generator = torch.Generator().manual_seed(3)
    base = meshes.icosphere(1)
    jitter = 0.05 * torch.randn(base.vertices.shape, generator=generator, dtype=torch.float64)
    return TriMesh(base.vertices + jitter, base.faces)


@pytest.fixture(scope="module")
def network():
    torch.manual_seed(0)
    return MLPField(vertex_features=1, hidden=(8,))


def test_the_mlp_field_is_differentiable_in_the_vertices_with_r_m_on_the_graph(sphere, network, single_thread):
    heights = sphere.vertices[:, 2:].clone()

    def field(vertices):
        return network(TriMesh(vertices, sphere.faces, validate=False), heights)

    vertices = sphere.vertices.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(field, (vertices,), eps=1e-6, atol=1e-8, rtol=1e-7)


@pytest.mark.parametrize("scheme", ["thesis", "stable"])
def test_a_flow_of_a_network_field_is_differentiable_in_the_vertices(sphere, network, scheme, single_thread):
    heights = sphere.vertices[:, 2:].clone()

    def transported(vertices):
        mesh = TriMesh(vertices, sphere.faces, validate=False)
        return flow(mesh, network(mesh, heights), heights, t=0.2, n=3, scheme=scheme, tol=TIGHT)

    vertices = sphere.vertices.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(transported, (vertices,), eps=1e-6, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("scheme", ["thesis", "stable", "auto"])
@pytest.mark.parametrize("t", [0.3, -0.3])
def test_a_learnable_time_keeps_its_gradient(sphere, network, scheme, t, single_thread):
    v = network(sphere, sphere.vertices[:, 2:]).detach()
    time = torch.tensor(t, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s: flow(sphere, v, t=s, n=3, scheme=scheme, tol=TIGHT), (time,))


def test_a_time_parameter_is_the_layer_s_and_learns(sphere, network, single_thread):
    v = network(sphere, sphere.vertices[:, 2:]).detach()
    layer = Flow(sphere, t=nn.Parameter(torch.tensor(0.3, dtype=torch.float64)), n=4, scheme="thesis", tol=TIGHT)
    assert [name for name, _ in layer.named_parameters()] == ["t"]
    layer(v)[-1].square().sum().backward()
    step = 1e-6
    ends = [flow(sphere, v, t=0.3 + s, n=4, scheme="thesis", tol=TIGHT)[-1].square().sum() for s in (step, -step)]
    torch.testing.assert_close(layer.t.grad, (ends[0] - ends[1]) / (2 * step), rtol=1e-6, atol=0)


def test_a_float_time_stays_a_fixed_grid(sphere):
    layer = Flow(sphere, t=0.3, n=4)
    assert list(layer.named_parameters()) == [] and layer.times.shape == (4,)
    torch.testing.assert_close(layer.times, torch.linspace(0, 0.3, 4, dtype=torch.float64))
