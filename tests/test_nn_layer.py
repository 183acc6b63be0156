"""The flow layer inside ML code: torch.compile, torch.func, shapes a network hands it."""
import pytest
import torch
from torch import nn
from torch.autograd import forward_ad

import torchflow
from torchflow import meshes
from torchflow.nn import Flow
from torchflow.nn.functional import flow, samples_as_channels


@pytest.fixture(scope="module")
def sphere():
    return meshes.icosphere(2)


@pytest.fixture(scope="module")
def field(sphere):
    return torchflow.fields.random_lb_field(sphere, k=8, seed=1)


class FlowBlock(nn.Module):
    """A DiffusionNet-style block: per-vertex linear, transport along a learned-free field, per-vertex linear."""

    def __init__(self, mesh, channels=4, samples=3):
        super().__init__()
        self.lift = nn.Linear(3, channels, dtype=torch.float64)
        self.flow = Flow(mesh, t=0.2 * mesh.characteristic_length, n=samples, tol=1e-12)
        self.head = nn.Linear(samples * channels, 1, dtype=torch.float64)

    def forward(self, x, v):
        transported = self.flow(v, torch.tanh(self.lift(x)))  # (n, |V|, C)
        return self.head(samples_as_channels(transported)).squeeze(-1)


def test_a_compiled_model_with_a_flow_block_trains_as_the_eager_one(sphere, field, single_thread):
    torch.manual_seed(0)
    eager = FlowBlock(sphere)
    compiled_model = FlowBlock(sphere)
    compiled_model.load_state_dict(eager.state_dict())
    compiled = torch.compile(compiled_model, backend="aot_eager")
    target = torch.sin(3 * sphere.vertices[:, 0])
    optimisers = [torch.optim.SGD(m.parameters(), lr=0.05) for m in (eager, compiled_model)]
    for _ in range(3):
        losses = []
        for model, optimiser in zip((eager, compiled), optimisers):
            optimiser.zero_grad()
            loss = (model(sphere.vertices, field) - target).square().mean()
            loss.backward()
            optimiser.step()
            losses.append(loss.detach())
        torch.testing.assert_close(losses[1], losses[0], rtol=1e-6, atol=0)
    for (name, a), (_, b) in zip(eager.named_parameters(), compiled_model.named_parameters()):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-12, msg=name)


@pytest.mark.parametrize("transform", ["vmap", "jvp", "forward_ad"])
@pytest.mark.parametrize("entry", ["flow", "flowlines", "expm_multiply"])
def test_torch_func_transforms_get_one_clear_not_implemented_error(sphere, field, transform, entry):
    def call(v):
        if entry == "flow":
            return flow(sphere, v, t=0.1, n=2)
        if entry == "flowlines":
            return torchflow.flowlines(sphere, v, 0.1, 2).points
        return torchflow.expm_multiply(torch.eye(3, dtype=torch.float64), v[:3], 1.0)

    with pytest.raises(NotImplementedError, match="reverse-mode autograd"):
        if transform == "vmap":
            torch.func.vmap(call)(field.unsqueeze(0).repeat(2, 1, 1))
        elif transform == "jvp":
            torch.func.jvp(call, (field,), (torch.ones_like(field),))
        else:
            with forward_ad.dual_level():
                call(forward_ad.make_dual(field, torch.ones_like(field)))


def test_double_backward_is_a_not_implemented_error(sphere, field):
    v = field.clone().requires_grad_(True)
    out = flow(sphere, v, t=0.1, n=2, scheme="thesis")
    with pytest.raises(NotImplementedError, match="first derivatives only"):
        torch.autograd.grad(out.square().sum(), v, create_graph=True)


def test_one_field_with_a_batch_of_features_is_each_feature_set_flowed(sphere, field):
    features = torch.randn(3, sphere.n_vertices, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    together = flow(sphere, field, features, t=0.2, n=3, tol=1e-12)
    apart = torch.stack([flow(sphere, field, x, t=0.2, n=3, tol=1e-12) for x in features])
    assert together.shape == (3, 3, sphere.n_vertices, 2)
    torch.testing.assert_close(together, apart, rtol=0, atol=1e-10)  # tol is relative to each column


@pytest.mark.parametrize("shape", [(4, 10, 3), (2, 4, 10, 3)])
def test_samples_as_channels_puts_each_time_beside_the_others(shape):
    out = torch.arange(torch.Size(shape).numel(), dtype=torch.float64).reshape(shape)
    moved = samples_as_channels(out)
    n, vertices, channels = shape[-3:]
    assert moved.shape == shape[:-3] + (vertices, n * channels)
    for s in range(n):
        torch.testing.assert_close(moved[..., s * channels:(s + 1) * channels], out[..., s, :, :])


@pytest.mark.parametrize("subdivisions", [3, 4])
def test_float32_at_its_tolerance_keeps_the_short_recurrence_and_meets_it(subdivisions):
    # Rounding of an orthonormal combination near float32's tolerance is no cancellation: the
    # solve must not redo its step with full orthogonalisation (about twice the products).
    mesh64 = meshes.icosphere(subdivisions)
    v64 = torchflow.fields.random_lb_field(mesh64, k=20, seed=0)
    X64 = torch.randn(mesh64.n_vertices, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    times = torch.linspace(0, 0.3 * mesh64.characteristic_length, 8, dtype=torch.float64)
    exact = torchflow.expm_multiply(torchflow.CovariantDerivative.of(mesh64)(v64), X64, times, tol=1e-13)
    mesh = mesh64.to(dtype=torch.float32)
    D = torchflow.CovariantDerivative.of(mesh)(v64.float())
    out, info = torchflow.expm_multiply(D, X64.float(), times.float(), return_info=True)
    assert info.orthogonalization == "incomplete" and info.rejected_steps == 0
    error = ((out.double() - exact).norm(dim=1) / X64.norm(dim=0)).max()
    assert error <= 1e-5


def test_under_autocast_the_solve_runs_in_the_mesh_dtype_and_gradients_reach_the_network(field):
    mesh = meshes.icosphere(2).to(dtype=torch.float32)
    v = field.float()
    torch.manual_seed(0)
    lift = nn.Linear(3, 2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        features = lift(mesh.vertices)
        assert features.dtype == torch.bfloat16
        out = flow(mesh, v, features, t=0.1, n=3)
    assert out.dtype == torch.float32
    reference = flow(mesh, v, features.float(), t=0.1, n=3)
    torch.testing.assert_close(out, reference)
    out.sum().backward()
    assert lift.weight.grad is not None and bool(torch.isfinite(lift.weight.grad).all())


def test_outside_autocast_a_lower_precision_is_refused(field):
    mesh = meshes.icosphere(2).to(dtype=torch.float32)
    with pytest.raises(TypeError, match="dtype torch.bfloat16"):
        flow(mesh, field.float(), mesh.vertices.to(torch.bfloat16), t=0.1, n=3)


@pytest.mark.parametrize("normalized", [False, True])
def test_an_mlp_field_of_batched_features_is_each_entry_s_field(normalized):
    from torchflow.nn import MLPField

    torch.manual_seed(0)
    mesh = meshes.icosphere(1)
    network = MLPField(vertex_features=2, hidden=(8,), normalized=normalized)
    features = torch.randn(3, mesh.n_vertices, 2, dtype=torch.float64)
    batched = network(mesh, features)
    assert batched.shape == (3, mesh.n_faces, 3)
    torch.testing.assert_close(batched, torch.stack([network(mesh, h) for h in features]), rtol=1e-14, atol=1e-14)
    assert flow(mesh, batched, t=0.1, n=3).shape == (3, 3, mesh.n_vertices, 3)
    with pytest.raises(ValueError, match=r"\(B, 42, 2\)"):
        network(mesh, torch.randn(2, 3, mesh.n_vertices, 2, dtype=torch.float64))


def test_warnings_from_inside_the_solves_point_at_the_caller():
    from torchflow.expm import ExpmToleranceWarning
    from torchflow.schemes import SchemeWarning

    with pytest.warns(ExpmToleranceWarning) as record:
        torchflow.expm_multiply(torch.eye(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64), 1.0, tol=1e-30)
    assert record[0].filename == __file__
    grid = meshes.grid(4, 4)  # the rotation's thesis flow leaves the box on this grid's corner rows
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=grid.dtype).expand(grid.n_faces, 3)
    spin = torchflow.fields.project(grid, torch.linalg.cross(axis, grid.face_centroids, dim=1))
    for call in (lambda: flow(grid, spin, t=0.4, n=3), lambda: Flow(grid, 0.4, 3)(spin)):
        with pytest.warns(SchemeWarning) as record:
            call()
        assert [r.filename for r in record if issubclass(r.category, SchemeWarning)] == [__file__]
