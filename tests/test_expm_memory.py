"""The Krylov basis under a memory budget, and results written into a caller's ``out``.

References are scipy's dense ``expm``; a budget must change the work (basis size, steps),
never the accuracy.
"""
import numpy as np
import pytest
import scipy.linalg
import scipy.sparse
import torch

from torchflow import covariant_derivative, fields, meshes
from torchflow.expm import expm_multiply
from torchflow.expm import memory, workspace
from torchflow.expm.memory import AUTO_FRACTION, MIN_BLOCKS, available_memory, basis_size

pytestmark = pytest.mark.usefixtures("single_thread")


def _advection(n=400, seed=0):
    """A sparse, non-symmetric 1-D upwind advection–diffusion matrix and a smooth B (n, 3)."""
    h = 1.0 / n
    main = -np.full(n, 2.0 / h**2 * 1e-4 + 1.0 / h)
    A = scipy.sparse.diags([main, np.full(n - 1, 1.0 / h + 1e-4 / h**2), np.full(n - 1, 1e-4 / h**2)], [0, -1, 1])
    x = np.linspace(0, 1, n)
    B = np.stack([np.exp(-((x - c) ** 2) / 0.002) for c in (0.2, 0.3, 0.4)], axis=1)
    return A.tocsr(), B


def _torch_csr(A):
    return torch.sparse_csr_tensor(
        torch.from_numpy(A.indptr).long(), torch.from_numpy(A.indices).long(), torch.from_numpy(A.data), A.shape,
        check_invariants=False,
    )


def _reference(A, B, times):
    dense = A.toarray()
    return np.stack([scipy.linalg.expm(t * dense) @ B for t in times])


def test_a_budget_shrinks_the_basis_and_keeps_the_accuracy():
    A, B = _advection()
    times = np.linspace(0, 0.3, 7)
    reference = _reference(A, B, times)
    A_t, B_t, t_t = _torch_csr(A), torch.from_numpy(B), torch.from_numpy(times)
    free, free_info = expm_multiply(A_t, B_t, t_t, tol=1e-10, return_info=True, max_memory=None)
    block = B.size * 8
    budget = 17 * block  # 16 blocks after the start block
    tight, info = expm_multiply(A_t, B_t, t_t, tol=1e-10, return_info=True, max_memory=budget)
    assert info.krylov_m_max == 16 and "memory" in info.krylov_m_max_reason
    assert max(info.krylov_sizes) <= 16 < max(free_info.krylov_sizes)
    assert info.accepted_steps > free_info.accepted_steps
    scale = np.linalg.norm(B, axis=0).max()
    for result in (free, tight):
        assert np.abs(result.numpy() - reference).max() <= 2e-10 * scale
    assert info.error_estimate <= 1e-10


def test_the_default_budget_leaves_a_mesh_flow_alone():
    mesh = meshes.icosphere(3)
    v = fields.normalize(mesh, fields.gradient(mesh, mesh.vertices[:, 2]))[0]
    times = torch.linspace(0, 0.2, 5, dtype=torch.float64)
    _, info = expm_multiply(covariant_derivative(mesh, v), mesh.vertices, times, return_info=True)
    assert info.krylov_m_max == 128 and info.krylov_m_max_reason == "m_max = 128"


def test_basis_size_rules():
    assert basis_size(128, 10, 3, torch.float64, "cpu", None) == (10, "n = 10 (the whole space)")
    size, reason = basis_size(128, 1000, 2, torch.float32, "cpu", 8 * 1000 * 2 * 4)
    assert size == MIN_BLOCKS and "room for" in reason  # 8 blocks fit, floored at MIN_BLOCKS
    assert basis_size(50, 1000, 2, torch.float64, "cpu", 1e12) == (50, "m_max = 50")
    size, _ = basis_size(1000, 10**6, 3, torch.float64, "cpu", "auto")
    usable = available_memory("cpu") + workspace.largest_pooled_bytes(torch.float64, "cpu")
    assert (size + 1) * 3 * 10**6 * 8 <= max(AUTO_FRACTION * usable, (MIN_BLOCKS + 1) * 24e6)
    for bad in (0, -5, "lots", True):
        with pytest.raises(ValueError, match="max_memory"):
            basis_size(10, 100, 1, torch.float64, "cpu", bad)


def test_the_automatic_budget_reuses_the_pooled_basis(monkeypatch):
    # The previous call's basis, held in the pool for the next call, is not in MemAvailable:
    # a repeated call must get the same basis, neither a smaller one (more steps) nor a
    # slightly larger one allocated beside the pooled one (a second basis in memory).
    n, k = 10**5, 3
    block = n * k * 8
    reported = int(20.5 * block / AUTO_FRACTION)
    monkeypatch.setattr(memory, "available_memory", lambda device: reported)
    monkeypatch.setattr(workspace, "_POOL", {})
    first, _ = basis_size(1000, n, k, torch.float64, "cpu", "auto")
    assert first == 19  # room for 20 blocks
    workspace.give(workspace.take((first + 1) * n * k, torch.float64, "cpu"))
    assert workspace.largest_pooled_bytes(torch.float64, "cpu") == (first + 1) * block
    assert workspace.largest_pooled_bytes(torch.float32, "cpu") == 0
    # What the system reports falls by the pooled buffer: the same basis.
    monkeypatch.setattr(memory, "available_memory", lambda device: reported - 20 * block)
    assert basis_size(1000, n, k, torch.float64, "cpu", "auto")[0] == first
    # Room for a block more than before: still the pooled basis, not fresh memory.
    monkeypatch.setattr(memory, "available_memory", lambda device: reported - 20 * block + int(block / AUTO_FRACTION))
    size, reason = basis_size(1000, n, k, torch.float64, "cpu", "auto")
    assert size == first and "reused" in reason
    # Far more: a larger basis, for which the solver frees the pooled one first.
    monkeypatch.setattr(memory, "available_memory", lambda device: 2 * reported)
    size, reason = basis_size(1000, n, k, torch.float64, "cpu", "auto")
    assert size + 1 == int(AUTO_FRACTION * (2 * reported + 20 * block) // block) and "included" in reason
    larger = workspace.take((size + 1) * n * k, torch.float64, "cpu", replace=True)
    assert workspace.largest_pooled_bytes(torch.float64, "cpu") == 0 and larger.numel() == (size + 1) * n * k


@pytest.mark.parametrize("method", ["krylov", "taylor", "dense"])
def test_out_receives_the_result(method):
    A, B = _advection(n=60)
    times = torch.linspace(0, 0.2, 6, dtype=torch.float64)
    A_t, B_t = _torch_csr(A), torch.from_numpy(B)
    expected = expm_multiply(A_t, B_t, times, method=method)
    out = torch.full_like(expected, float("nan"))
    returned = expm_multiply(A_t, B_t, times, method=method, out=out)
    assert returned.data_ptr() == out.data_ptr()
    torch.testing.assert_close(out, expected, rtol=0, atol=0)


@pytest.mark.parametrize("method", ["krylov", "taylor"])
def test_float32_samples_of_a_float64_solve_are_rounded_once(method):
    A, B = _advection(n=60)
    times = torch.linspace(0, 0.2, 6, dtype=torch.float64)
    A_t, B_t = _torch_csr(A), torch.from_numpy(B)
    expected = expm_multiply(A_t, B_t, times, method=method, tol=1e-12)
    out = torch.empty(expected.shape, dtype=torch.float32)
    expm_multiply(A_t, B_t, times, method=method, tol=1e-12, out=out)
    # A float32 solve would be off by ~1e-6; rounding the float64 samples is within half an ulp.
    torch.testing.assert_close(out, expected.float(), rtol=2**-24, atol=1e-30)


@pytest.mark.parametrize(
    "out, error, message",
    [
        (torch.empty(5, 60, 2, dtype=torch.float64), ValueError, "shape"),
        (torch.empty(6, 60, 3, dtype=torch.float16), TypeError, "float32 or float64"),
        (torch.empty(6, 3, 60, dtype=torch.float64).transpose(1, 2), ValueError, "contiguous"),
        (np.empty((6, 60, 3)), TypeError, "dense torch.Tensor"),
    ],
)
def test_bad_out_is_refused(out, error, message):
    A, B = _advection(n=60)
    with pytest.raises(error, match=message):
        expm_multiply(_torch_csr(A), torch.from_numpy(B), torch.linspace(0, 0.2, 6, dtype=torch.float64), out=out)


def test_out_is_refused_under_autograd():
    A, B = _advection(n=60)
    B_t = torch.from_numpy(B).requires_grad_()
    with pytest.raises(ValueError, match="require grad"):
        expm_multiply(_torch_csr(A), B_t, torch.linspace(0, 0.2, 6, dtype=torch.float64), out=torch.empty(6, 60, 3, dtype=torch.float64))


def test_flowlines_write_float32_samples_into_out():
    from torchflow import flowlines

    mesh = meshes.icosphere(3)
    v = fields.normalize(mesh, fields.gradient(mesh, mesh.vertices[:, 2]))[0]
    expected = flowlines(mesh, v, 0.1, n=6, tol=1e-12).points
    lines = flowlines(mesh, v, 0.1, n=6, tol=1e-12, sample_dtype=torch.float32)
    assert lines.points.dtype == torch.float32
    torch.testing.assert_close(lines.points, expected.float(), rtol=2**-24, atol=1e-30)
    out = torch.empty(6, mesh.n_vertices, 3, dtype=torch.float64)
    assert flowlines(mesh, v, 0.1, n=6, tol=1e-12, out=out).points.data_ptr() == out.data_ptr()
    torch.testing.assert_close(out, expected, rtol=0, atol=0)
    with pytest.raises(TypeError, match="sample_dtype"):
        flowlines(mesh, v, 0.1, n=6, sample_dtype=torch.float16)
    with pytest.raises(TypeError, match="out has dtype"):
        flowlines(mesh, v, 0.1, n=6, out=out, sample_dtype=torch.float32)
