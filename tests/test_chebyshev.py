"""The Chebyshev adjoint (torchflow.expm.chebyshev): its bounds, its approximant, its gradients.

References: numpy eigenvalues of the Hermitian and skew parts (the field-of-values box),
scipy's expm with an independent numpy evaluation of the planned recurrence (the error
bound), autograd through torch.linalg.matrix_exp and the Krylov adjoint (the gradients).
"""
import numpy as np
import pytest
import scipy.linalg
import torch

from helpers import MatrixFree
from torchflow import fields, meshes
from torchflow.expm import chebyshev, expm_multiply
from torchflow.expm.transpose import transposed_csr
from torchflow.operators import CovariantDerivative, csr_tensor

pytestmark = pytest.mark.usefixtures("single_thread")


def _advection(n=12, seed=0, dissipation=0.2):
    """A skew matrix plus a small symmetric part: field of values a tall thin box."""
    generator = torch.Generator().manual_seed(seed)
    M = torch.randn(n, n, generator=generator, dtype=torch.float64)
    return 3 * (M - M.T) + dissipation * (M + M.T) / 2


def _diffusion(n=12):
    """−L of a path graph, scaled: real negative spectrum, a wide flat box."""
    L = 2 * torch.eye(n, dtype=torch.float64) - torch.diag(torch.ones(n - 1, dtype=torch.float64), 1)
    return -20 * (L - torch.diag(torch.ones(n - 1, dtype=torch.float64), -1))


def _hump(n=10):
    """Strongly non-normal: ‖exp(tA)‖ humps before it decays."""
    generator = torch.Generator().manual_seed(3)
    upper = torch.triu(torch.randn(n, n, generator=generator, dtype=torch.float64) * 4, 1)
    keep = torch.rand(n, n, generator=generator) < 0.5
    return torch.where(keep, upper, 0.0) - torch.diag(torch.linspace(1, 3, n, dtype=torch.float64))


MATRICES = {"advection": _advection, "diffusion": _diffusion, "hump": _hump}


def _sparse_with_pattern(dense, symmetric):
    """CSR with the zeros of ``dense`` dropped; ``symmetric`` keeps a symmetric pattern."""
    generator = torch.Generator().manual_seed(5)
    keep = torch.rand(dense.shape, generator=generator) < 0.4
    keep = keep | torch.eye(dense.shape[0], dtype=torch.bool)
    if symmetric:
        keep = keep | keep.T
    else:
        keep = keep & ~keep.T | torch.eye(dense.shape[0], dtype=torch.bool)
    return torch.where(keep, dense, 0.0)


@pytest.mark.parametrize("name", sorted(MATRICES))
def test_box_contains_the_field_of_values(name):
    A = MATRICES[name]()
    box = chebyshev.field_of_values_box(A, A.T.contiguous())
    symmetric = ((A + A.T) / 2).numpy()
    skew_hermitian = ((A - A.T) / 2j).numpy()
    real = np.linalg.eigvalsh(symmetric)
    imaginary = np.abs(np.linalg.eigvalsh(skew_hermitian)).max()
    assert box.real_low <= real.min() + 1e-12 and real.max() <= box.real_high + 1e-12
    assert imaginary <= box.imaginary + 1e-12
    # Random points of W(A) lie in the box too.
    x = np.random.default_rng(0).standard_normal((200, A.shape[0])) + 1j * np.random.default_rng(1).standard_normal(
        (200, A.shape[0])
    )
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    points = np.einsum("pi,ij,pj->p", x.conj(), A.numpy(), x)
    assert (points.real >= box.real_low - 1e-12).all() and (points.real <= box.real_high + 1e-12).all()
    assert (np.abs(points.imag) <= box.imaginary + 1e-12).all()


@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
def test_transposed_csr_through_its_pattern_cache(index_dtype):
    # The same pattern twice (the second a cache hit, with other values), then another one.
    for seed, values_seed in ((0, 0), (0, 1), (1, 2)):
        keep = torch.rand(40, 40, generator=torch.Generator().manual_seed(seed)) < 0.1
        M = torch.where(keep, torch.randn(40, 40, generator=torch.Generator().manual_seed(values_seed),
                                          dtype=torch.float64), 0.0)
        pattern = M.to_sparse_csr()
        A = torch.sparse_csr_tensor(pattern.crow_indices().to(index_dtype), pattern.col_indices().to(index_dtype),
                                    pattern.values(), M.shape, check_invariants=True)
        transposed = transposed_csr(A)
        assert torch.equal(transposed.to_dense(), M.T)
        assert torch.equal(transposed.col_indices(), M.T.to_sparse_csr().col_indices())


@pytest.mark.parametrize("symmetric", [True, False])
def test_sparse_box_equals_the_dense_box(symmetric):
    dense = _sparse_with_pattern(_advection(), symmetric)
    A = dense.to_sparse_csr()
    got = chebyshev.field_of_values_box(A, transposed_csr(A))
    expected = chebyshev.field_of_values_box(dense, dense.T.contiguous())
    for field in ("real_low", "real_high", "imaginary"):
        assert getattr(got, field) == pytest.approx(getattr(expected, field), rel=1e-12, abs=1e-12)


def _approximant(A, plan, t):
    """p_t(A) = Σ_j a_j(t) Q_j((A − cI)/γ), evaluated densely in numpy (independent of the adjoint)."""
    A = A.numpy()
    identity = np.eye(len(A))
    M = (A - plan.center * identity) / plan.focus
    a = plan.coefficients([t])[0]
    previous, current = identity, M
    total = a[0] * identity + a[1] * M
    for j in range(2, plan.degree):
        previous, current = current, 2 * M @ current + plan.sign * previous
        total += a[j] * current
    return total


@pytest.mark.parametrize("name", sorted(MATRICES))
@pytest.mark.parametrize("tol", [1e-4, 1e-10])
def test_planned_approximant_meets_its_bound(name, tol):
    A = MATRICES[name]()
    times = [-0.3, 0.05, 0.2, 0.5]
    box = chebyshev.field_of_values_box(A, A.T.contiguous())
    plan = chebyshev.plan(box, times, tol, with_matrix=True)
    assert plan.bound <= tol
    if name != "hump":
        assert plan.orientation == ("real" if name == "diffusion" else "imaginary")
    for t in times:
        exact = scipy.linalg.expm(t * A.numpy())
        error = np.linalg.norm(_approximant(A, plan, t) - exact, 2)
        # The bound is on truncation; rounding adds ε-level error relative to ‖exp(tA)‖
        # (e^24 for the diffusion run backwards in time).
        assert error <= plan.bound + 1e-12 * max(1.0, np.linalg.norm(exact, 2)), (t, error, plan)
    # A looser tolerance takes fewer terms.
    shorter = chebyshev.plan(box, times, tol * 1e3, with_matrix=False)
    assert shorter.degree < plan.degree


def _reference_gradients(A, B, times, W):
    A, B = (x.detach().clone().requires_grad_() for x in (A, B))
    Y = torch.stack([torch.linalg.matrix_exp(t * A) @ B for t in times])
    return torch.autograd.grad((W * Y).sum(), (A, B))


@pytest.mark.parametrize("name", sorted(MATRICES))
@pytest.mark.parametrize("sparse", [False, True])
def test_chebyshev_gradients_match_matrix_exp(name, sparse):
    dense = MATRICES[name]()
    n = dense.shape[0]
    generator = torch.Generator().manual_seed(8)
    B = torch.randn(n, 3, dtype=torch.float64, generator=generator)
    times = [0.7, 0.3, 0.0, -0.2, -0.6]
    W = torch.randn(len(times), n, 3, dtype=torch.float64, generator=generator)
    expected_A, expected_B = _reference_gradients(dense, B, times, W)
    B_ = B.clone().requires_grad_()
    if sparse:
        pattern = dense.to_sparse_csr()
        values = pattern.values().clone().requires_grad_()
        A = csr_tensor(pattern.crow_indices(), pattern.col_indices(), values, dense.shape)
        leaf, expected_A = values, expected_A[dense != 0]
    else:
        A = leaf = dense.clone().requires_grad_()
    Y, info = expm_multiply(A, B_, times, tol=1e-11, adjoint="chebyshev", return_info=True)
    got_A, got_B = torch.autograd.grad((W * Y).sum(), (leaf, B_))
    assert info.adjoint.startswith("chebyshev")
    scale = float(expected_A.abs().max())
    torch.testing.assert_close(got_A, expected_A, rtol=1e-8, atol=1e-9 * scale)
    torch.testing.assert_close(got_B, expected_B, rtol=1e-8, atol=1e-9 * float(expected_B.abs().max()))


@pytest.mark.parametrize("scale", [0.0, -0.7])
def test_chebyshev_gradients_of_a_multiple_of_the_identity(scale):
    # A zero-width field of values: the plan still resolves exp(tA) and its derivative.
    A = scale * torch.eye(6, dtype=torch.float64)
    B = torch.randn(6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(15))
    times = [0.0, 0.5, 1.5]
    W = torch.randn(3, 6, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(16))
    expected = _reference_gradients(A, B, times, W)
    inputs = [A.clone().requires_grad_(), B.clone().requires_grad_()]
    got = torch.autograd.grad((W * expm_multiply(*inputs, times, tol=1e-10, adjoint="chebyshev")).sum(), inputs)
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-8, atol=1e-9 * float(e.abs().max()))


def test_chebyshev_at_time_zero_only():
    A = _advection().requires_grad_()
    B = torch.randn(12, 3, dtype=torch.float64, requires_grad=True)
    W = torch.randn(12, 3, dtype=torch.float64)
    gA, gB = torch.autograd.grad((W * expm_multiply(A, B, 0.0, adjoint="chebyshev")).sum(), (A, B))
    assert torch.equal(gA, torch.zeros_like(gA)) and torch.equal(gB, W)


def test_chunks_carry_the_recurrence(monkeypatch):
    # Chunks of 3 blocks (a partial one last) give the gradient of one long chunk.
    dense = _advection(n=16, seed=2)
    B = torch.randn(16, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(9))
    times = torch.linspace(0, 1, 7, dtype=torch.float64)
    W = torch.randn(7, 16, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(10))

    def gradients():
        A, B_ = dense.clone().requires_grad_(), B.clone().requires_grad_()
        Y, info = expm_multiply(A, B_, times, tol=1e-10, adjoint="chebyshev", return_info=True)
        return torch.autograd.grad((W * Y).sum(), (A, B_)), info

    (long_A, long_B), info = gradients()
    degree = int(info.adjoint.split()[-1].rstrip(")"))
    assert degree > 10 and degree % 3
    monkeypatch.setattr(chebyshev, "CHUNK", 3)
    (short_A, short_B), _ = gradients()
    torch.testing.assert_close(short_A, long_A, rtol=1e-12, atol=1e-12 * float(long_A.abs().max()))
    torch.testing.assert_close(short_B, long_B, rtol=1e-12, atol=1e-12 * float(long_B.abs().max()))


def test_chebyshev_gradient_of_B_alone():
    A = _advection()
    B = torch.randn(12, 3, dtype=torch.float64, requires_grad=True)
    W = torch.randn(3, 12, 3, dtype=torch.float64)
    times = [0.1, 0.4, 0.9]
    (got,) = torch.autograd.grad((W * expm_multiply(A, B, times, adjoint="chebyshev")).sum(), B)
    expected = sum(torch.linalg.matrix_exp(t * A.T) @ W[i] for i, t in enumerate(times))
    torch.testing.assert_close(got, expected, rtol=1e-7, atol=1e-8 * float(expected.abs().max()))


def test_chebyshev_in_float32():
    A = _advection()
    generator = torch.Generator().manual_seed(12)
    B = torch.randn(12, 3, dtype=torch.float64, generator=generator)
    times = [0.2, 0.5, 1.0]
    W = torch.randn(3, 12, 3, dtype=torch.float64, generator=generator)
    expected = _reference_gradients(A, B, times, W)
    inputs = [x.float().requires_grad_() for x in (A, B)]
    got = torch.autograd.grad((W.float() * expm_multiply(*inputs, times, adjoint="chebyshev")).sum(), inputs)
    for g, e in zip(got, expected):
        assert g.dtype == torch.float32
        assert float((g.double() - e).norm() / e.norm()) <= 1e-4


def _mesh_problem():
    mesh = meshes.icosphere(3)
    v = fields.random_lb_field(mesh, k=6, seed=4)
    values = CovariantDerivative(mesh)(v, check=False)
    times = torch.linspace(0, 0.2 * mesh.characteristic_length, 12, dtype=torch.float64)
    W = torch.randn(12, mesh.n_vertices, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(14))
    return mesh, values, times, W


def _mesh_gradient(values, vertices, times, W, adjoint, last_only=False, tol=1e-8):
    leaf = values.values().clone().requires_grad_()
    A = csr_tensor(values.crow_indices(), values.col_indices(), leaf, values.shape)
    Y, info = expm_multiply(A, vertices, times, tol=tol, adjoint=adjoint, return_info=True)
    loss = (W[-1] * Y[-1]).sum() if last_only else (W * Y).sum()
    (grad,) = torch.autograd.grad(loss, leaf)
    return grad, info


def test_auto_takes_chebyshev_for_many_outputs_and_agrees_with_the_krylov_adjoint():
    mesh, values, times, W = _mesh_problem()
    reference, info = _mesh_gradient(values, mesh.vertices, times, W, "solver", tol=1e-12)
    assert info.adjoint == "solver"
    got, info = _mesh_gradient(values, mesh.vertices, times, W, "auto")
    assert info.adjoint.startswith("chebyshev")
    assert float((got - reference).norm() / reference.norm()) <= 1e-8
    # A loss on the last output alone is one Krylov λ solve: auto keeps the solver's adjoint.
    _, info = _mesh_gradient(values, mesh.vertices, times, W, "auto", last_only=True)
    assert info.adjoint == "solver"


def test_auto_falls_back_beyond_the_degree_cap(monkeypatch):
    mesh, values, times, W = _mesh_problem()
    monkeypatch.setattr(chebyshev, "DEGREE_MAX", 8)
    _, info = _mesh_gradient(values, mesh.vertices, times, W, "auto")
    assert info.adjoint == "solver"
    # The cap is auto's: asked for, the Chebyshev adjoint runs at any degree.
    _, info = _mesh_gradient(values, mesh.vertices, times, W, "chebyshev")
    assert info.adjoint.startswith("chebyshev") and int(info.adjoint.split()[-1].rstrip(")")) > 8


def test_adjoint_argument_errors():
    A = _advection()
    B = torch.randn(12, 2, dtype=torch.float64, requires_grad=True)
    with pytest.raises(ValueError, match="unknown adjoint"):
        expm_multiply(A, B, [0.5], adjoint="reverse")
    with pytest.raises(ValueError, match="matrix-free"):
        expm_multiply(MatrixFree(A), B, [0.5], adjoint="chebyshev")
