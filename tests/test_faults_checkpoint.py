"""Checkpoints of the nn modules: the state a module loads is the state it uses.

A module built on mesh A, saved with ``torch.save(module.state_dict())`` and loaded (with
torch's default ``weights_only=True``) into a placeholder built on mesh B of the same
sizes, must compute what the original computes; each reference below is the original
module (or a fresh module built on the mesh the loaded module should hold).
"""
import io
import warnings

import pytest
import torch
from torch import nn

from torchflow import fields, flowlines, geodesic, meshes
from torchflow.nn import FaceField, Flow, MLPField, PotentialField, SpectralField
from torchflow.nn.modules import CheckpointWarning

# Meshes of 42 and 48 vertices: threads only add overhead there.
pytestmark = pytest.mark.usefixtures("single_thread")

TIMES = dict(t=0.1, n=3)


def _rotated_jittered(mesh, seed=0):
    """The same connectivity, rotated, scaled by 1.3 and jittered: another mesh of the same sizes."""
    generator = torch.Generator().manual_seed(seed)
    rotation = torch.linalg.qr(torch.randn(3, 3, dtype=mesh.dtype, generator=generator))[0]
    jitter = 0.02 * torch.randn(mesh.vertices.shape, dtype=mesh.dtype, generator=generator)
    return mesh.with_vertices(1.3 * mesh.vertices @ rotation.T + jitter)


PAIRS = {
    "icosphere": lambda: (meshes.icosphere(1), _rotated_jittered(meshes.icosphere(1))),
    "torus": lambda: (
        meshes.torus(1.0, 0.4, major_sections=8, minor_sections=6),
        meshes.torus(1.5, 0.3, major_sections=8, minor_sections=6),
    ),
}


def _field(kind, mesh):
    torch.manual_seed(0)
    if kind == "face":
        return FaceField(mesh, normalized=True)
    if kind == "potential":
        return PotentialField(mesh, normalized=True)
    return SpectralField(mesh, 4)


def _round_trip(state):
    """torch.save then torch.load with torch's defaults (weights_only=True)."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer)


def _pickled(module, **load):
    buffer = io.BytesIO()
    torch.save(module, buffer)
    buffer.seek(0)
    return torch.load(buffer, **load)


@pytest.mark.parametrize("pair", sorted(PAIRS))
def test_flow_loaded_onto_another_mesh_flows_on_the_loaded_mesh(pair):
    mesh_a, mesh_b = PAIRS[pair]()
    v = fields.random_lb_field(mesh_a, k=4, seed=0)
    original = Flow(mesh_a, scheme="thesis", **TIMES)
    placeholder = Flow(mesh_b, scheme="thesis", **TIMES)
    placeholder.load_state_dict(_round_trip(original.state_dict()))
    torch.testing.assert_close(placeholder(v), original(v), rtol=0, atol=1e-12)
    torch.testing.assert_close(placeholder.mesh.vertices, mesh_a.vertices, rtol=0, atol=0)
    torch.testing.assert_close(placeholder.mesh.face_areas, mesh_a.face_areas, rtol=0, atol=1e-15)


@pytest.mark.parametrize("pair", sorted(PAIRS))
@pytest.mark.parametrize("kind", ["face", "potential", "spectral"])
def test_field_loaded_onto_another_mesh_holds_the_loaded_mesh(kind, pair):
    mesh_a, mesh_b = PAIRS[pair]()
    original = _field(kind, mesh_a)
    with torch.no_grad():
        for parameter in original.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    placeholder = _field(kind, mesh_b)
    placeholder.load_state_dict(_round_trip(original.state_dict()))
    torch.testing.assert_close(placeholder(), original(), rtol=0, atol=1e-12)
    # What the module hands on (e.g. to a Flow built on module.mesh) is the loaded mesh.
    torch.testing.assert_close(placeholder.mesh.vertices, mesh_a.vertices, rtol=0, atol=0)
    torch.testing.assert_close(placeholder.mesh.face_normals, placeholder.normals, rtol=0, atol=1e-15)
    flow_of = lambda module: Flow(module.mesh, scheme="thesis", **TIMES)(module())  # noqa: E731
    torch.testing.assert_close(flow_of(placeholder), flow_of(original), rtol=0, atol=1e-12)


def test_gradients_reach_the_parameters_after_a_load():
    mesh_a, mesh_b = PAIRS["icosphere"]()
    features = torch.randn(mesh_a.n_vertices, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    weights = torch.randn(3, mesh_a.n_vertices, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))

    def gradients(field, layer):
        (weights * layer(field(), features)).sum().backward()
        return [parameter.grad for parameter in field.parameters()]

    field_a, layer_a = _field("spectral", mesh_a), Flow(mesh_a, scheme="thesis", **TIMES)
    field_b, layer_b = _field("spectral", mesh_b), Flow(mesh_b, scheme="thesis", **TIMES)
    field_b.load_state_dict(_round_trip(field_a.state_dict()))
    layer_b.load_state_dict(_round_trip(layer_a.state_dict()))
    expected = gradients(field_a, layer_a)
    got = gradients(field_b, layer_b)
    assert all(g is not None for g in got)
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=0, atol=1e-10)


def test_a_mesh_handed_out_is_not_changed_by_a_later_load():
    mesh_a, mesh_b = PAIRS["icosphere"]()
    module = Flow(mesh_b, **TIMES).float()
    handed_out = module.mesh
    areas = handed_out.face_areas.clone()
    module.load_state_dict(Flow(mesh_a, **TIMES).state_dict())
    torch.testing.assert_close(handed_out.vertices, mesh_b.vertices.float(), rtol=0, atol=0)
    torch.testing.assert_close(handed_out.face_areas, areas, rtol=0, atol=0)
    torch.testing.assert_close(module.mesh.vertices, mesh_a.vertices.float(), rtol=0, atol=0)


@pytest.mark.parametrize("strict", [True, False])
def test_a_state_dict_of_another_size_is_refused_by_torch(strict):
    big, small = meshes.icosphere(2), meshes.icosphere(1)
    module = Flow(small, **TIMES)
    mismatch = r"size mismatch for vertices: copying a param with shape torch.Size\(\[162, 3\]\)"
    with pytest.raises(RuntimeError, match=mismatch):
        module.load_state_dict(Flow(big, **TIMES).state_dict(), strict=strict)
    field = SpectralField(small, 4)
    with pytest.raises(RuntimeError, match="size mismatch for eigen_gradients"):
        field.load_state_dict(SpectralField(small, 5).state_dict(), strict=strict)
    torch.testing.assert_close(module.mesh.vertices, small.vertices, rtol=0, atol=0)
    torch.testing.assert_close(field.mesh.vertices, small.vertices, rtol=0, atol=0)


@pytest.mark.parametrize("kind", ["face", "potential", "spectral"])
def test_strict_false_without_the_mesh_keeps_the_module_on_its_mesh(kind):
    mesh_a, mesh_b = PAIRS["icosphere"]()
    state = _field(kind, mesh_a).state_dict()
    parameters = {name: value for name, value in state.items() if name in dict(_field(kind, mesh_b).named_parameters())}

    def expected():
        # A module on mesh B holding the loaded parameters and B's own per-mesh buffers.
        reference = _field(kind, mesh_b)
        reference.load_state_dict(parameters, strict=False)
        return reference

    only_parameters = _field(kind, mesh_b)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        result = only_parameters.load_state_dict(parameters, strict=False)
    assert set(result.missing_keys) >= {"vertices", "faces", "normals"}
    torch.testing.assert_close(only_parameters(), expected()(), rtol=0, atol=1e-12)
    torch.testing.assert_close(only_parameters.mesh.vertices, mesh_b.vertices, rtol=0, atol=0)

    # The per-mesh buffers of mesh A, without mesh A: the module keeps mesh B's own, and says so.
    without_mesh = {name: value for name, value in state.items() if name not in ("vertices", "faces")}
    module = _field(kind, mesh_b)
    own = {name: buffer.clone() for name, buffer in module.named_buffers() if name not in ("vertices", "faces")}
    with pytest.warns(CheckpointWarning, match="normals") as record:
        module.load_state_dict(without_mesh, strict=False)
    assert record[0].filename == __file__
    torch.testing.assert_close(module(), expected()(), rtol=0, atol=1e-12)
    for name, buffer in own.items():
        torch.testing.assert_close(getattr(module, name), buffer, rtol=0, atol=0)


def test_modules_inside_a_model_load_by_their_prefix():
    mesh_a, mesh_b = PAIRS["icosphere"]()

    def model(mesh):
        return nn.ModuleDict({"field": _field("potential", mesh), "flow": Flow(mesh, scheme="thesis", **TIMES)})

    def run(m):
        return m["flow"](m["field"]())

    original, placeholder = model(mesh_a), model(mesh_b)
    placeholder.load_state_dict(_round_trip(original.state_dict()))
    torch.testing.assert_close(run(placeholder), run(original), rtol=0, atol=1e-12)
    without_mesh = {k: v for k, v in original.state_dict().items() if not k.endswith(("vertices", "faces"))}
    other = model(mesh_b)
    with pytest.warns(CheckpointWarning, match=r"field\.normals") as record:
        other.load_state_dict(without_mesh, strict=False)
    assert other["field"].mesh.vertices.equal(mesh_b.vertices) and other["flow"].mesh.vertices.equal(mesh_b.vertices)
    assert len(record) == 1


@pytest.mark.parametrize("kind", ["face", "potential", "spectral"])
def test_strict_false_per_mesh_buffers_of_the_same_mesh_load_quietly(kind):
    mesh = meshes.icosphere(1)
    state = _field(kind, mesh).state_dict()
    state = {name: value for name, value in state.items() if name not in ("vertices", "faces")}
    module = _field(kind, mesh)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CheckpointWarning)
        module.load_state_dict(state, strict=False)


@pytest.mark.parametrize("kind", ["face", "potential", "spectral"])
def test_strict_false_mesh_without_its_buffers_rebuilds_them(kind):
    mesh_a, mesh_b = PAIRS["icosphere"]()
    original = _field(kind, mesh_a)
    buffers = {name for name, _ in original.named_buffers()} - {"vertices", "faces"}
    state = {name: value for name, value in original.state_dict().items() if name not in buffers}
    placeholder = _field(kind, mesh_b)
    placeholder.load_state_dict(state, strict=False)
    for name in buffers:
        torch.testing.assert_close(getattr(placeholder, name), getattr(original, name), rtol=0, atol=1e-12)
    torch.testing.assert_close(placeholder(), original(), rtol=0, atol=1e-12)


def test_mesh_free_flow_round_trips():
    mesh = meshes.icosphere(1)
    v = fields.random_lb_field(mesh, k=4, seed=0)
    original = Flow(scheme="thesis", **TIMES)
    placeholder = Flow(scheme="thesis", **TIMES)
    placeholder.load_state_dict(_round_trip(original.state_dict()))
    torch.testing.assert_close(placeholder(mesh, v), original(mesh, v), rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="Unexpected key"):
        placeholder.load_state_dict(Flow(mesh, **TIMES).state_dict())


def _modules(mesh):
    torch.manual_seed(0)
    return {
        Flow: (Flow(mesh, scheme="thesis", **TIMES), lambda m: m(fields.random_lb_field(mesh, k=4, seed=0))),
        FaceField: (FaceField(mesh), lambda m: m()),
        PotentialField: (PotentialField(mesh, normalized=True), lambda m: m()),
        SpectralField: (SpectralField(mesh, 4), lambda m: m()),
        MLPField: (MLPField(hidden=(8,)), lambda m: m(mesh)),
    }


@pytest.mark.parametrize("cls", [Flow, FaceField, PotentialField, SpectralField, MLPField], ids=lambda c: c.__name__)
def test_whole_modules_pickle_as_documented(cls):
    mesh = meshes.icosphere(1)
    # A factorisation in the mesh's cache (not picklable) must not stop the module's pickle.
    geodesic.geodesic_distance(mesh, [0], method="heat")
    module, run = _modules(mesh)[cls]
    expected = run(module)
    torch.testing.assert_close(run(_pickled(module, weights_only=False)), expected, rtol=0, atol=0)
    allowed = [cls] + ([nn.Sequential, nn.Linear, nn.SiLU] if cls is MLPField else [])
    with torch.serialization.safe_globals(allowed):
        loaded = _pickled(module)
    torch.testing.assert_close(run(loaded), expected, rtol=0, atol=0)
    if cls is not MLPField:
        torch.testing.assert_close(loaded.mesh.vertices, mesh.vertices, rtol=0, atol=0)


def test_flowlines_and_meshes_pickle_with_weights_only_false():
    mesh = meshes.icosphere(1)
    result = flowlines(mesh, fields.random_lb_field(mesh, k=4, seed=0), **TIMES)
    loaded = _pickled(result, weights_only=False)
    torch.testing.assert_close(loaded.points, result.points, rtol=0, atol=0)
    torch.testing.assert_close(_pickled(mesh, weights_only=False).vertices, mesh.vertices, rtol=0, atol=0)
