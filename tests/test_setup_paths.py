"""The fast setup paths (issue 12) against plain, independent formulations of the same quantities."""
import importlib
import warnings

import pytest
import torch

from helpers import bumpy_sphere, random_tangent_field
from torchflow.flowlines import FlowlineEscapeWarning, escaped_flowlines

# The module, not the function of the same name that torchflow exports.
flowlines_module = importlib.import_module("torchflow.flowlines")


def escaped_reference(mesh, v, points, times, factor):
    """The escape test written out over the whole (n, |V|, 3) array at once."""
    speed = torch.linalg.vector_norm(v, dim=1).max()
    excess = (points.double() - mesh.vertices).abs() - (times.abs() * speed).view(-1, 1, 1)
    return ~(excess.amax(dim=(0, 2)) <= factor * mesh.local_edge_lengths)


@pytest.mark.parametrize("block", [7, 2**17])
@pytest.mark.parametrize("sample_dtype", [torch.float64, torch.float32])
def test_escape_check_in_blocks_matches_the_whole_array_test(monkeypatch, block, sample_dtype):
    mesh = bumpy_sphere(2)
    v = random_tangent_field(mesh)
    times = torch.linspace(-0.05, 0.1, 5, dtype=torch.float64)
    generator = torch.Generator().manual_seed(1)
    noise = torch.randn(5, mesh.n_vertices, 3, generator=generator, dtype=torch.float64)
    points = mesh.vertices + 0.6 * mesh.mean_edge_length * noise
    points[4, 11, 2] = float("nan")
    points[0, 40, 0] = float("inf")
    points = points.to(sample_dtype)
    monkeypatch.setattr(flowlines_module, "_ESCAPE_BLOCK_ELEMENTS", block)
    expected = escaped_reference(mesh, v, points, times, 1.5)
    assert 0 < int(expected.sum()) < mesh.n_vertices  # some escape, some do not
    with pytest.warns(FlowlineEscapeWarning, match=f"{int(expected.sum())} of {mesh.n_vertices} flowlines"):
        escaped = escaped_flowlines(mesh, v, points, times, factor=1.5)
    assert torch.equal(escaped, expected) and bool(escaped[11]) and bool(escaped[40])


def test_escape_check_is_silent_when_nothing_escapes():
    mesh = bumpy_sphere(2)
    v = random_tangent_field(mesh)
    times = torch.linspace(0, 0.1, 3, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        escaped = escaped_flowlines(mesh, v, mesh.vertices.expand(3, -1, -1), times)
    assert not bool(escaped.any())
