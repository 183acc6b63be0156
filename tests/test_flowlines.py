"""Flowlines against the sphere's exact flows, the thesis's invariances, and real meshes."""
import math
import warnings
import zipfile

import numpy as np
import pytest
import torch

from helpers import random_tangent_field, shared_mesh_path
from torchflow import FlowlineEscapeWarning, TriMesh, fields, flowlines, meshes
from torchflow.flow import closest_points, escaped_flowlines
from torchflow.time_grid import default_sample_count

# Max error over all vertices and samples (in units of r_M), v = β grad Z, t = 0.2 r_M,
# 30 samples, measured with an independent implementation (issue 4 / METHOD.md).
REFERENCE_GRADIENT_ERRORS = {3: 4.1e-3, 4: 1.9e-3}
# Shared meshes without slivers (SOURCES.md: min angle above 20 degrees).
WELL_SHAPED = {"teddy.off", "bunny.obj", "cat.obj", "hand.obj"}


def max_sphere_error(subdivisions, kind, dtype=torch.float64):
    mesh = meshes.icosphere(subdivisions, dtype=dtype)
    case = fields.sphere.height_gradient(mesh) if kind == "gradient" else fields.sphere.height_rotation(mesh)
    result = flowlines(mesh, case.field, 0.2 * mesh.characteristic_length, 30)
    exact = case.exact_flow(mesh.vertices, result.times)
    return float(torch.linalg.vector_norm(result.points - exact, dim=2).max()) / mesh.characteristic_length


@pytest.mark.parametrize("subdivisions", [3, 4])
def test_gradient_field_reaches_the_reference_discretization_error(subdivisions):
    error = max_sphere_error(subdivisions, "gradient")
    assert error <= 1.05 * REFERENCE_GRADIENT_ERRORS[subdivisions]


@pytest.mark.parametrize("kind", ["gradient", "rotation"])
def test_error_falls_with_refinement(kind):
    coarse, fine = max_sphere_error(3, kind), max_sphere_error(4, kind)
    # First order in the edge length, which halves per subdivision.
    assert 1.6 < coarse / fine < 2.6


def test_rotation_field_keeps_heights():
    mesh = meshes.icosphere(3)
    case = fields.sphere.height_rotation(mesh)
    result = flowlines(mesh, case.field, 0.2, 10)
    assert float((result.points[..., 2] - mesh.vertices[:, 2]).abs().max()) < 5e-3


def test_invariance_under_rotation_scale_and_translation(bumpy):
    """Theorem 4.1: flowlines of (sRX + b, sRv) are sR X(t) + b."""
    v = random_tangent_field(bumpy)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64))
    R, s, b = q * torch.sign(torch.linalg.det(q)), 2.5, torch.tensor([0.3, -1.0, 4.0], dtype=torch.float64)
    moved = TriMesh(s * bumpy.vertices @ R.T + b, bumpy.faces)
    original = flowlines(bumpy, v, 0.1, 8, tol=1e-12)
    transformed = flowlines(moved, s * v @ R.T, 0.1, 8, tol=1e-12)
    torch.testing.assert_close(transformed.points, s * original.points @ R.T + b, rtol=0, atol=1e-9)


def test_field_scaling_equals_time_scaling(bumpy):
    """Lemma 5.1.1: the flow of αv at time t is the flow of v at time αt."""
    v = random_tangent_field(bumpy)
    fast = flowlines(bumpy, 3.0 * v, 0.05, 6, tol=1e-12)
    slow = flowlines(bumpy, v, 0.15, 6, tol=1e-12)
    torch.testing.assert_close(fast.points, slow.points, rtol=0, atol=1e-10)


def test_zero_field_leaves_vertices_in_place(bumpy):
    result = flowlines(bumpy, torch.zeros(bumpy.n_faces, 3, dtype=torch.float64), 0.2, 5)
    torch.testing.assert_close(result.points, bumpy.vertices.expand(5, -1, -1), rtol=0, atol=1e-15)
    assert not bool(result.escaped.any())


def test_float32_agrees_with_float64():
    error64 = max_sphere_error(3, "gradient")
    error32 = max_sphere_error(3, "gradient", dtype=torch.float32)
    assert abs(error32 - error64) < 1e-4


def test_result_object(bumpy):
    v = random_tangent_field(bumpy)
    result = flowlines(bumpy, v, 0.1, 7)
    assert result.points.shape == (7, bumpy.n_vertices, 3)
    torch.testing.assert_close(result.times, torch.linspace(0, 0.1, 7, dtype=torch.float64))
    torch.testing.assert_close(result.points[0], bumpy.vertices, rtol=0, atol=1e-12)
    torch.testing.assert_close(result.polyline(5), result.points[:, 5])
    segment_sum = sum(float(torch.linalg.vector_norm(result.points[i + 1, 5] - result.points[i, 5])) for i in range(6))
    assert math.isclose(float(result.lengths()[5]), segment_sum, rel_tol=1e-12)
    assert result.info.matvecs > 0
    assert result.field is v


def test_explicit_times_and_default_sample_count(bumpy):
    v = random_tangent_field(bumpy)
    times = torch.tensor([0.05, 0.1, 0.3], dtype=torch.float64)
    result = flowlines(bumpy, v, times=times)
    grid = flowlines(bumpy, v, 0.3, 7, tol=1e-12)
    torch.testing.assert_close(result.points[-1], grid.points[-1], rtol=0, atol=1e-7)
    t = 0.1 * bumpy.characteristic_length
    assert default_sample_count(bumpy, t) == 30
    assert flowlines(bumpy, v, t).n_samples == 30
    assert default_sample_count(bumpy, 1e-6) == 2


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({}, "give the flow time t"),
        ({"t": 0.1, "times": [0.0, 0.1]}, "either t .* or times"),
        ({"t": 0.1, "n": 1}, "n must be at least 2"),
        ({"t": float("nan")}, "t must be finite"),
        ({"times": [[0.0, 0.1]]}, "times must be a non-empty 1-D"),
    ],
)
def test_bad_times_raise(bumpy, kwargs, message):
    with pytest.raises(ValueError, match=message):
        flowlines(bumpy, random_tangent_field(bumpy), **kwargs)


def test_escape_detection_flags_samples_beyond_the_speed_bound(bumpy):
    v = random_tangent_field(bumpy)
    times = torch.linspace(0, 0.1, 4, dtype=torch.float64)
    points = bumpy.vertices.expand(4, -1, -1).clone()
    speed = float(torch.linalg.vector_norm(v, dim=1).max())
    points[3, 7] += torch.tensor([0.1 * speed + 5 * bumpy.mean_edge_length, 0, 0], dtype=torch.float64)
    points[2, 9] = float("nan")
    with pytest.warns(FlowlineEscapeWarning, match="2 of 162 flowlines moved further"):
        escaped = escaped_flowlines(bumpy, v, points, times, factor=1.0)
    assert torch.nonzero(escaped).flatten().tolist() == [7, 9]


def test_projection_puts_samples_on_the_surface():
    mesh = meshes.icosphere(2)
    case = fields.sphere.height_gradient(mesh)
    free = flowlines(mesh, case.field, 0.3, 5)
    snapped = flowlines(mesh, case.field, 0.3, 5, project=True)
    assert float(free.distance_to_surface().max()) > 1e-3
    radii = torch.linalg.vector_norm(snapped.points, dim=2)
    # Inside the inscribed sphere of the icosphere's faces, at most the sagitta from 1.
    assert float(radii.max()) <= 1 + 1e-12 and float(radii.min()) > 0.97
    torch.testing.assert_close(snapped.distance_to_surface(), free.distance_to_surface())


def test_save_npz(tmp_path, bumpy):
    result = flowlines(bumpy, random_tangent_field(bumpy), 0.1, 4)
    path = result.save(tmp_path / "lines.npz")
    loaded = np.load(path)
    np.testing.assert_array_equal(loaded["points"], result.points.numpy())
    np.testing.assert_array_equal(loaded["faces"], bumpy.faces.numpy())
    with pytest.raises(ValueError, match="unsupported flowline format"):
        result.save(tmp_path / "lines.txt")


def test_save_npz_uncompressed_holds_the_same_arrays_stored(tmp_path, bumpy):
    result = flowlines(bumpy, random_tangent_field(bumpy), 0.1, 4)
    packed = result.save(tmp_path / "packed.npz")
    stored = result.save(tmp_path / "stored.npz", compress=False)
    with zipfile.ZipFile(packed) as archive:
        assert {entry.compress_type for entry in archive.infolist()} == {zipfile.ZIP_DEFLATED}
    with zipfile.ZipFile(stored) as archive:
        assert {entry.compress_type for entry in archive.infolist()} == {zipfile.ZIP_STORED}
    with np.load(packed) as a, np.load(stored) as b:
        assert sorted(a.files) == sorted(b.files) == ["faces", "field", "points", "times", "vertices"]
        for name in a.files:
            np.testing.assert_array_equal(a[name], b[name])
    with pytest.raises(ValueError, match="compress=False applies to .npz"):
        result.save(tmp_path / "lines.ply", compress=False)


@pytest.mark.parametrize(
    "name", ["teddy.off", "bunny.obj", "cat.obj", "frog.obj", "hand.obj", "camelhead.off", "rocker_arm.obj"]
)
def test_real_meshes_with_random_lb_fields(name):
    with warnings.catch_warnings():
        # Folded creases on frog and camelhead warn at load; the flow is still computed.
        warnings.simplefilter("ignore")
        mesh = TriMesh.load(shared_mesh_path(name))
    v = fields.random_lb_field(mesh, k=20, seed=0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = flowlines(mesh, v, 0.1 * mesh.characteristic_length, 10)
    assert torch.isfinite(result.points).all()
    assert result.escaped.shape == (mesh.n_vertices,)
    escape_warnings = [w for w in caught if issubclass(w.category, FlowlineEscapeWarning)]
    assert bool(result.escaped.any()) == bool(escape_warnings)
    # Drift off the surface: the end points of every 7th flowline, in mean edge lengths.
    _, distance = closest_points(mesh, result.points[-1, ::7])
    drift = float(distance.max()) / mesh.mean_edge_length
    print(f"{name}: max end-point distance to the surface {drift:.3f} mean edge lengths, {int(result.escaped.sum())} escaped")
    if name in WELL_SHAPED:
        assert drift < 1.0 and not bool(result.escaped.any())
