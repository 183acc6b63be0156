"""Gradients of expm_multiply (the adjoint Function of torchflow.expm.function), float64.

Both backward passes run: ``adjoint="solver"`` (the method's own adjoint: Krylov or
quadrature) and ``adjoint="chebyshev"`` (torchflow.expm.chebyshev; its own identities are
in test_chebyshev.py). References: torch.autograd.gradcheck (central differences) and
autograd through torch.linalg.matrix_exp; for the flow, central differences in the field
and the positions.
"""
import math

import numpy as np
import pytest
import torch

from helpers import MatrixFree
from torchflow import fields, flowlines, meshes
from torchflow.expm import METHODS, expm_multiply
from torchflow.expm.quadrature_gradient import quadrature_rule
from torchflow.operators import CovariantDerivative, csr_tensor

TOL = 1e-12
# The ode method's defaults (rtol = tol / 100) reach its error floor at tol = 1e-12 only slowly.
OPTIONS = {"krylov": {}, "taylor": {}, "dense": {}, "ode": {"rtol": 1e-12, "atol": 1e-12}}
ADJOINTS = ["solver", "chebyshev"]
GRIDS = {
    "from_zero": [0.0, 0.4, 1.0],
    "not_from_zero": [0.2, 0.5, 0.9],
    "negative": [-0.1, -0.45, -1.0],
    "through_zero": [0.6, 0.0, -0.3, -0.8],
}


pytestmark = pytest.mark.usefixtures("single_thread")


def _matrix(name):
    """A small dense float64 test matrix; the sparse cases keep their zeros as the pattern."""
    generator = torch.Generator().manual_seed(3)
    if name == "random":
        return torch.randn(8, 8, generator=generator, dtype=torch.float64) / 2
    if name == "sparse":
        A = torch.randn(12, 12, generator=generator, dtype=torch.float64)
        keep = torch.rand(12, 12, generator=generator) < 0.3
        return torch.where(keep | torch.eye(12, dtype=torch.bool), A, 0.0)
    if name == "nonnormal":
        # ‖exp(tA)‖ humps to ≈ 20 before decaying: a strongly non-normal upper triangle.
        upper = torch.triu(torch.randn(10, 10, generator=generator, dtype=torch.float64) * 4, 1)
        keep = torch.rand(10, 10, generator=generator) < 0.5
        return torch.where(keep, upper, 0.0) - torch.diag(torch.linspace(1, 3, 10, dtype=torch.float64))
    raise KeyError(name)


def _csr_from(dense, values):
    pattern = dense.to_sparse_csr()
    return torch.sparse_csr_tensor(
        pattern.crow_indices(), pattern.col_indices(), values, dense.shape, check_invariants=True
    )


def _pattern_entries(dense_matrix, like):
    """Entries of ``dense_matrix`` at the stored positions of the CSR ``like`` (nnz,)."""
    crow = like.crow_indices()
    rows = torch.repeat_interleave(torch.arange(like.shape[0]), crow[1:] - crow[:-1])
    return dense_matrix[rows, like.col_indices()]


def _reference_gradients(A, B, times, W):
    """∂/∂(A, B, t) of Σ_i ⟨W_i, matrix_exp(t_i A) B⟩ by autograd."""
    A, B, times = (x.detach().clone().requires_grad_() for x in (A, B, times))
    Y = torch.stack([torch.linalg.matrix_exp(t * A) @ B for t in times])
    return torch.autograd.grad((W * Y).sum(), (A, B, times))


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("matrix", ["random", "sparse", "nonnormal"])
@pytest.mark.parametrize("grid", sorted(GRIDS))
@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_gradcheck_sparse_values_B_and_t(method, matrix, grid, adjoint):
    dense = _matrix(matrix)
    n = dense.shape[0]
    values = dense.to_sparse_csr().values().clone().requires_grad_()
    B = torch.randn(n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1), requires_grad=True)
    times = torch.tensor(GRIDS[grid], dtype=torch.float64, requires_grad=True)

    def f(values, B, times):
        return expm_multiply(
            _csr_from(dense, values), B, times, method=method, tol=TOL, adjoint=adjoint, **OPTIONS[method]
        )

    # Central differences with eps = 1e-6 on outputs accurate to ~1e-12 · ‖X‖: errors ~1e-6.
    assert torch.autograd.gradcheck(f, (values, B, times), eps=1e-6, atol=1e-5, rtol=1e-4, fast_mode=True)


# The full Jacobian (every column by central differences) for the methods fast enough;
# "ode" is covered by the randomized checks above.
@pytest.mark.parametrize("method", ["dense", "krylov", "taylor"])
@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_gradcheck_full_jacobian_dense(method, adjoint):
    A = _matrix("random")[:6, :6].clone().requires_grad_()
    B = torch.randn(6, dtype=torch.float64, generator=torch.Generator().manual_seed(2), requires_grad=True)
    times = torch.tensor([0.3, 0.8], dtype=torch.float64, requires_grad=True)

    def f(A, B, times):
        return expm_multiply(A, B, times, method=method, tol=TOL, adjoint=adjoint, **OPTIONS[method])

    assert torch.autograd.gradcheck(f, (A, B, times), eps=1e-6, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("method", sorted(METHODS))
@pytest.mark.parametrize("grid", sorted(GRIDS))
@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_gradients_match_matrix_exp(method, grid, adjoint):
    A = _matrix("nonnormal")
    n = A.shape[0]
    generator = torch.Generator().manual_seed(4)
    B = torch.randn(n, 3, dtype=torch.float64, generator=generator)
    times = torch.tensor(GRIDS[grid], dtype=torch.float64)
    W = torch.randn(len(times), n, 3, dtype=torch.float64, generator=generator)
    expected = _reference_gradients(A, B, times, W)
    inputs = [x.clone().requires_grad_() for x in (A, B, times)]
    Y, info = expm_multiply(*inputs, method=method, tol=TOL, adjoint=adjoint, return_info=True, **OPTIONS[method])
    got = torch.autograd.grad((W * Y).sum(), inputs)
    assert info.adjoint.startswith(adjoint)
    for name, g, e in zip("ABt", got, expected):
        torch.testing.assert_close(g, e, rtol=1e-8, atol=1e-8 * float(e.abs().max()), msg=f"d{name}")


@pytest.mark.parametrize("used", [[11], [3, 11], [0, 5], [2]])
@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_gradients_of_a_loss_on_some_outputs(used, adjoint):
    # Zero output gradients merge intervals into one adjoint call; none beyond the last.
    A = _matrix("nonnormal")
    generator = torch.Generator().manual_seed(13)
    B = torch.randn(10, 2, dtype=torch.float64, generator=generator)
    times = torch.linspace(-0.1, -1.2, 12, dtype=torch.float64)
    W = torch.zeros(12, 10, 2, dtype=torch.float64)
    W[used] = torch.randn(len(used), 10, 2, dtype=torch.float64, generator=generator)
    expected = _reference_gradients(A, B, times, W)
    inputs = [x.clone().requires_grad_() for x in (A, B, times)]
    got = torch.autograd.grad((W * expm_multiply(*inputs, tol=TOL, adjoint=adjoint)).sum(), inputs)
    for name, g, e in zip("ABt", got, expected):
        torch.testing.assert_close(g, e, rtol=1e-8, atol=1e-8 * float(e.abs().max()), msg=f"d{name}")


@pytest.mark.parametrize("m_max", [8, 12])
@pytest.mark.parametrize("used", ["all", "last"])
def test_krylov_adjoint_across_many_steps_and_both_sweeps(m_max, used):
    # Small bases force several Krylov steps per sweep, in the forward and in every λ
    # solve: the exact integral must split pieces at both kinds of step boundaries and
    # rebuild the forward bases it no longer holds.
    A = _matrix("nonnormal")
    generator = torch.Generator().manual_seed(21)
    B = torch.randn(10, 2, dtype=torch.float64, generator=generator)
    times = torch.tensor([1.1, 0.7, 0.2, -0.4, -0.9], dtype=torch.float64)
    W = torch.randn(len(times), 10, 2, dtype=torch.float64, generator=generator)
    if used == "last":
        W[1:-1] = 0
    expected = _reference_gradients(A, B, times, W)
    sparse = A.to_sparse_csr()
    values = sparse.values().clone().requires_grad_()
    inputs = [values, B.clone().requires_grad_(), times.clone().requires_grad_()]
    matrix = csr_tensor(sparse.crow_indices(), sparse.col_indices(), values, A.shape)
    # Incomplete orthogonalisation: a full basis of n = 10 blocks would be exact in one step.
    Y, info = expm_multiply(
        matrix, *inputs[1:], tol=TOL, m_max=m_max, orth="incomplete", adjoint="solver", return_info=True
    )
    assert len(info.krylov_sizes) > 2
    got = torch.autograd.grad((W * Y).sum(), inputs)
    expected = (_pattern_entries(expected[0], sparse),) + tuple(expected[1:])
    for name, g, e in zip("ABt", got, expected):
        torch.testing.assert_close(g, e, rtol=1e-8, atol=1e-8 * float(e.abs().max()), msg=f"d{name}")


@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_second_backward_with_retained_graph_rebuilds_the_released_bases(adjoint):
    A = _matrix("sparse").to_sparse_csr()
    values = A.values().clone().requires_grad_()
    matrix = csr_tensor(A.crow_indices(), A.col_indices(), values, A.shape)
    B = torch.randn(12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(23))
    Y = expm_multiply(matrix, B, [0.3, 0.8, 1.5], tol=TOL, m_max=8, adjoint=adjoint)
    loss = (Y**2).sum()
    (first,) = torch.autograd.grad(loss, values, retain_graph=True)
    (second,) = torch.autograd.grad(loss, values)
    torch.testing.assert_close(first, second, rtol=1e-10, atol=0)


@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_adjoint_in_float32_meets_its_tolerance(adjoint):
    A = _matrix("random")
    generator = torch.Generator().manual_seed(22)
    B = torch.randn(8, 3, dtype=torch.float64, generator=generator)
    times = torch.linspace(0, 1, 6, dtype=torch.float64)
    W = torch.randn(6, 8, 3, dtype=torch.float64, generator=generator)
    expected = _reference_gradients(A, B, times, W)
    inputs = [x.float().requires_grad_() for x in (A, B, times)]
    got = torch.autograd.grad((W.float() * expm_multiply(*inputs, adjoint=adjoint)).sum(), inputs)
    for name, g, e in zip("ABt", got, expected):
        assert g.dtype == torch.float32
        assert float((g.double() - e).norm() / e.norm()) <= 1e-4, f"d{name}"


@pytest.mark.parametrize("method", ["krylov", "taylor"])
@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_sparse_gradient_lives_on_the_pattern(method, adjoint):
    dense = _matrix("sparse")
    A = dense.to_sparse_csr().requires_grad_()
    B = torch.randn(12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    times = torch.tensor([0.25, 0.5, 1.0], dtype=torch.float64)
    W = torch.randn(3, 12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(6))
    (W * expm_multiply(A, B, times, method=method, tol=TOL, adjoint=adjoint)).sum().backward()
    assert A.grad.layout == torch.sparse_csr
    assert torch.equal(A.grad.crow_indices(), A.crow_indices())
    assert torch.equal(A.grad.col_indices(), A.col_indices())
    dense_gradient = _reference_gradients(dense, B, times, W)[0]
    torch.testing.assert_close(A.grad.values(), _pattern_entries(dense_gradient, A), rtol=1e-8, atol=1e-9)
    # COO input: converted to CSR once, the gradient reaches the COO values.
    coo_values = dense.to_sparse_coo().values().clone().requires_grad_()
    coo = torch.sparse_coo_tensor(dense.to_sparse_coo().indices(), coo_values, dense.shape, check_invariants=True)
    (W * expm_multiply(coo, B, times, method=method, tol=TOL, adjoint=adjoint)).sum().backward()
    torch.testing.assert_close(coo_values.grad, A.grad.values(), rtol=1e-10, atol=1e-12)


def test_csr_tensor_gradient_on_the_pattern():
    dense = _matrix("sparse")
    pattern = dense.to_sparse_csr()
    values = pattern.values().clone().requires_grad_()
    A = csr_tensor(pattern.crow_indices(), pattern.col_indices(), values, dense.shape)
    weights = torch.randn(values.shape, dtype=torch.float64)
    (A.values() * weights).sum().backward()
    torch.testing.assert_close(values.grad, weights, rtol=0, atol=0)
    # A dense incoming gradient (torch's own sparse product) is gathered on the pattern.
    values.grad = None
    X = torch.randn(12, 2, dtype=torch.float64)
    (csr_tensor(pattern.crow_indices(), pattern.col_indices(), values, dense.shape) @ X).sum().backward()
    expected = _pattern_entries(X.sum(1).expand(12, 12), pattern)
    torch.testing.assert_close(values.grad, expected, rtol=1e-12, atol=1e-12)


def test_matrix_free_operator_gets_B_and_t_gradients():
    A = _matrix("random")
    B = torch.randn(8, 2, dtype=torch.float64, requires_grad=True)
    times = torch.tensor([-0.5, 0.0, 0.7], dtype=torch.float64, requires_grad=True)
    W = torch.randn(3, 8, 2, dtype=torch.float64)
    Y, info = expm_multiply(MatrixFree(A), B, times, tol=TOL, return_info=True)
    got = torch.autograd.grad((W * Y).sum(), (B, times))
    assert info.adjoint == "solver"  # no entries to bound the field of values with
    expected = _reference_gradients(A, B, times, W)[1:]
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_shapes_scalar_time_vector_B_and_info(adjoint):
    A = _matrix("random").requires_grad_()
    B = torch.randn(8, dtype=torch.float64, requires_grad=True)
    t = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    Y, info = expm_multiply(A, B, t, tol=TOL, adjoint=adjoint, small="krylov", return_info=True)
    assert Y.shape == (8,) and info.matvecs > 0
    gA, gB, gt = torch.autograd.grad(Y.sum(), (A, B, t))
    assert gA.shape == (8, 8) and gB.shape == (8,) and gt.shape == ()
    expected = _reference_gradients(A, B.unsqueeze(1), t.reshape(1), torch.ones(1, 8, 1, dtype=torch.float64))
    torch.testing.assert_close(gA, expected[0], rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(gt, expected[2][0], rtol=1e-9, atol=1e-10)
    # Without any input requiring grad the solver runs plainly.
    assert not expm_multiply(A.detach(), B.detach(), 0.7).requires_grad


@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_gradient_accuracy_follows_tol(adjoint):
    # A stiff interval (‖A‖ h ≈ 40) exercises the composite rule: the error follows tol.
    n = 16
    A = 100 * (torch.diag(-2 * torch.ones(n, dtype=torch.float64)) + torch.diag(torch.ones(n - 1, dtype=torch.float64), 1)
               + torch.diag(torch.ones(n - 1, dtype=torch.float64), -1) * 0.5)
    B = torch.randn(n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
    times = torch.tensor([0.05, 0.1], dtype=torch.float64)
    W = torch.randn(2, n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
    expected = _reference_gradients(A, B, times, W)[0]
    scale = float(expected.abs().max())
    for tol in (1e-4, 1e-8):
        A_ = A.clone().requires_grad_()
        (W * expm_multiply(A_, B, times, tol=tol, adjoint=adjoint)).sum().backward()
        assert float((A_.grad - expected).abs().max()) <= 10 * tol * scale


def test_quadrature_rule_is_symmetric_and_resolves_the_rate():
    for rate_length, tol in ((0.0, 1e-8), (3.0, 1e-8), (200.0, 1e-12), (5.0, 1e-5)):
        nodes, weights = quadrature_rule(rate_length, tol)
        assert abs(weights.sum() - 1) < 1e-14
        assert abs(nodes + nodes[::-1] - 1).max() < 1e-14
        # ∫_0^1 e^{r (x − 1)} dx with r = 2ρh, the bound's worst case (the integrand is at most 1).
        rate = 2 * rate_length
        exact = -math.expm1(-rate) / rate if rate else 1.0
        assert abs(float((weights * np.exp(rate * (nodes - 1))).sum()) - exact) <= tol


def test_double_backward_raises():
    A = _matrix("random").requires_grad_()
    B = torch.randn(8, 2, dtype=torch.float64)
    with pytest.raises(RuntimeError, match="first derivatives only: double backward"):
        torch.autograd.grad(expm_multiply(A, B, [0.5, 1.0]).sum(), A, create_graph=True)


def _tangent(mesh, generator):
    v = torch.randn(mesh.n_faces, 3, dtype=torch.float64, generator=generator)
    normals = mesh.face_normals
    return v - (v * normals).sum(1, keepdim=True) * normals


def _central_difference(f, x, direction, eps=1e-6):
    with torch.no_grad():
        return (f(x + eps * direction) - f(x - eps * direction)) / (2 * eps)


@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_field_gradient_through_flowlines(adjoint):
    mesh = meshes.icosphere(1)
    v = fields.random_lb_field(mesh, k=6, seed=0).requires_grad_()
    W = torch.randn(5, mesh.n_vertices, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(9))

    def loss(field):
        return (W * flowlines(mesh, field, 0.3, 5, tol=TOL, adjoint=adjoint).points).sum()

    loss(v).backward()
    direction = _tangent(mesh, torch.Generator().manual_seed(10))
    expected = _central_difference(loss, v.detach(), direction)
    assert abs(float((v.grad * direction).sum()) - float(expected)) <= 1e-6 * max(1.0, abs(float(expected)))


@pytest.mark.parametrize("adjoint", ADJOINTS)
def test_position_gradient_through_the_operator(adjoint):
    mesh = meshes.icosphere(1)
    build = CovariantDerivative(mesh)
    v = fields.random_lb_field(mesh, k=6, seed=1)
    times = torch.linspace(0, 0.3, 4, dtype=torch.float64)
    W = torch.randn(4, mesh.n_vertices, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(11))

    def loss(vertices):
        D = build(v, vertices=vertices, check=False)
        return (W * expm_multiply(D, vertices, times, tol=TOL, adjoint=adjoint)).sum()

    X = mesh.vertices.clone().requires_grad_()
    loss(X).backward()
    direction = torch.randn(X.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(12))
    expected = _central_difference(loss, X.detach(), direction)
    assert abs(float((X.grad * direction).sum()) - float(expected)) <= 1e-6 * max(1.0, abs(float(expected)))
