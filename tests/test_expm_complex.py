"""Complex and mixed real/complex operands, sparse B, exhausted Krylov spaces and the automatic dense choice.

References: ``torch.linalg.matrix_exp`` in complex128 (values, and gradients by torch's
own autograd through it), ``torch.autograd.gradcheck`` (finite differences in the real
and imaginary parts) and scipy's ``expm``.
"""
import warnings

import numpy as np
import pytest
import scipy.linalg
import torch

from helpers import MatrixFree, load_script
from torchflow.expm import expm_multiply
from torchflow.operators import csr_tensor

pytestmark = pytest.mark.usefixtures("single_thread")

TIMES = [1.1, 0.4, 0.0, -0.7]
# Relative error reached, per dtype, at the default tol (1e-8 / 1e-5) on these problems.
REACHED = {torch.complex128: 1e-7, torch.complex64: 1e-4}


def _complex_matrix(n, seed, density=0.3):
    generator = torch.Generator().manual_seed(seed)
    real, imag, keep = (torch.rand(n, n, generator=generator, dtype=torch.float64) for _ in range(3))
    return torch.where(keep < density, torch.complex(real - 0.5, imag - 0.5), 0) * (3 / (density * n) ** 0.5)


def _reference(A, B, times):
    A, B = A.to(torch.complex128), B.to(torch.complex128)
    return torch.stack([torch.linalg.matrix_exp(t * A) @ B for t in times])


def _relative_error(X, reference):
    return float((X.to(torch.complex128) - reference).abs().max() / reference.abs().max())


def _as(kind, A):
    if kind == "csr":
        return A.to_sparse_csr()
    if kind == "free":
        return MatrixFree(A)
    return A


@pytest.mark.parametrize("dtype", [torch.complex128, torch.complex64])
@pytest.mark.parametrize("kind", ["dense", "csr", "free"])
@pytest.mark.parametrize(
    "method, options",
    [("krylov", {}), ("krylov", {"small": "krylov"}), ("krylov", {"orth": "incomplete"}), ("taylor", {}),
     ("ode", {}), ("dense", {})],
)
def test_complex_operands_on_every_method(dtype, kind, method, options):
    if kind == "free" and method == "taylor":
        pytest.skip("taylor needs the entries of A")
    A, B = _complex_matrix(40, 1).to(dtype), _complex_matrix(40, 2)[:, :3].to(dtype)
    X, info = expm_multiply(_as(kind, A), B, TIMES, method=method, return_info=True, **options)
    assert X.dtype == dtype and X.shape == (len(TIMES), 40, 3)
    assert _relative_error(X, _reference(A, B, TIMES)) <= REACHED[dtype]


@pytest.mark.parametrize(
    "a_dtype, b_dtype, expected",
    [(torch.float64, torch.complex128, torch.complex128), (torch.complex128, torch.float64, torch.complex128),
     (torch.float32, torch.complex64, torch.complex64), (torch.float64, torch.complex64, torch.complex128),
     (torch.complex64, torch.float64, torch.complex128)],
)
@pytest.mark.parametrize("kind", ["dense", "csr", "free"])
def test_real_against_complex_is_promoted_as_in_scipy(a_dtype, b_dtype, expected, kind):
    A = _complex_matrix(30, 3)
    A = (A.real if not a_dtype.is_complex else A).to(a_dtype)
    B = _complex_matrix(30, 4)[:, :2]
    B = (B if b_dtype.is_complex else B.real).to(b_dtype)
    operator = _as(kind, A)
    if kind == "free":
        operator.dtype = a_dtype  # a declared dtype: the operator keeps it
    X = expm_multiply(operator, B, [0.5, 1.0], small="krylov")
    assert X.dtype == expected
    reached = REACHED[expected]
    if kind == "free":
        # A matrix-free operator applies A in its own dtype, so its products round at that
        # precision (complex64 A, float64 B: complex128 blocks, complex64 products).
        reached = max(reached, 20 * torch.finfo(a_dtype).eps)
    assert _relative_error(X, _reference(A, B, [0.5, 1.0])) <= reached
    assert expected == torch.promote_types(a_dtype, b_dtype)


def test_real_real_dtype_mismatch_is_still_refused():
    with pytest.raises(TypeError, match="A has dtype torch.float32 but B has dtype torch.float64"):
        expm_multiply(torch.eye(3), torch.ones(3, dtype=torch.float64), 1.0)


@pytest.mark.parametrize("layout", ["coo", "csr"])
def test_sparse_B_equals_its_dense_version(layout):
    A = _complex_matrix(50, 5)
    dense = torch.zeros(50, 4, dtype=torch.complex128)
    dense[[3, 17, 40], [0, 2, 3]] = torch.tensor([1.0, 2j, -1 + 1j], dtype=torch.complex128)
    sparse = dense.to_sparse() if layout == "coo" else dense.to_sparse_csr()
    torch.testing.assert_close(expm_multiply(A, sparse, TIMES), expm_multiply(A, dense, TIMES), rtol=0, atol=0)


@pytest.mark.parametrize("dtype, tol", [(torch.complex128, 1e-10), (torch.complex64, 1e-5)])
def test_skew_hermitian_flow_conserves_the_norm(dtype, tol):
    # A = −iH, H Hermitian (a 1-D Schrödinger operator): exp(tA) is unitary.
    n = 400
    main = 2 + torch.linspace(-1, 1, n, dtype=torch.float64) ** 2 * 50
    H = torch.diag(main) - torch.diag(torch.ones(n - 1, dtype=torch.float64), 1) - torch.diag(
        torch.ones(n - 1, dtype=torch.float64), -1
    )
    A = (-1j * H * 40).to(dtype).to_sparse_csr()
    x = torch.linspace(-1, 1, n, dtype=torch.float64)
    B = (torch.exp(-((x + 0.3) / 0.05) ** 2) * torch.exp(1j * 60 * x)).to(dtype)
    # (max|t|·‖A‖₁ ≈ 2200 ≥ n: the default would run "dense".)
    times = torch.linspace(0, 1, 11, dtype=dtype.to_real())
    X, info = expm_multiply(A, B, times, tol=tol, small="krylov", return_info=True)
    assert info.method == "krylov"
    drift = (torch.linalg.vector_norm(X, dim=1) / torch.linalg.vector_norm(B) - 1).abs().max()
    assert drift <= 2 * tol
    assert _relative_error(X[-1:], _reference(A.to_dense(), B[:, None], [1.0])[..., 0]) <= 20 * tol


def _loss_inputs(kind, a_dtype, b_dtype):
    A = _complex_matrix(10, 7, density=0.5)
    A = (A if a_dtype.is_complex else A.real).to(a_dtype)
    B = _complex_matrix(10, 8)[:, :2]
    B = (B if b_dtype.is_complex else B.real).to(b_dtype)
    times = torch.tensor([0.9, 0.3, -0.5], dtype=torch.float64)
    W = _complex_matrix(10, 9)[:, :6].T.reshape(3, 10, 2)
    return A, B, times, W


@pytest.mark.parametrize("kind", ["dense", "csr"])
@pytest.mark.parametrize(
    "a_dtype, b_dtype", [(torch.complex128, torch.complex128), (torch.float64, torch.complex128),
                         (torch.complex128, torch.float64)]
)
@pytest.mark.parametrize("options", [{}, {"small": "krylov"}, {"method": "taylor"}])
def test_complex_gradients_follow_torch_through_matrix_exp(kind, a_dtype, b_dtype, options):
    A0, B0, times0, W = _loss_inputs(kind, a_dtype, b_dtype)
    A, B, times = (x.clone().requires_grad_() for x in (A0, B0, times0))
    expected = torch.autograd.grad(
        (W.conj() * _reference(A, B, times)).real.sum(), (A, B, times)
    )
    B, times = B0.clone().requires_grad_(), times0.clone().requires_grad_()
    if kind == "csr":
        pattern = A0.to_sparse_csr()
        values = pattern.values().clone().requires_grad_()
        matrix = csr_tensor(pattern.crow_indices(), pattern.col_indices(), values, A0.shape)
        expected = (expected[0][A0 != 0],) + expected[1:]  # row-major: the CSR order
    else:
        values = matrix = A0.clone().requires_grad_()
    Y = expm_multiply(matrix, B, times, tol=1e-12, **options)
    got = torch.autograd.grad((W.conj() * Y).real.sum(), (values, B, times))
    for g, e in zip(got, expected):
        assert g.dtype == e.dtype
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("options", [{}, {"small": "krylov"}])
def test_complex_gradients_pass_gradcheck(options):
    A, B, times, _ = _loss_inputs("dense", torch.complex128, torch.complex128)
    inputs = tuple(x.clone().requires_grad_() for x in (A, B, times))
    assert torch.autograd.gradcheck(
        lambda a, b, t: expm_multiply(a, b, t, tol=1e-12, **options), inputs, eps=1e-6, atol=1e-6, rtol=1e-5
    )


def test_matrix_free_complex_gradients_reach_B_and_t():
    A, B0, times0, W = _loss_inputs("dense", torch.complex128, torch.complex128)
    B, times = B0.clone().requires_grad_(), times0.clone().requires_grad_()
    expected = torch.autograd.grad((W.conj() * _reference(A, B, times)).real.sum(), (B, times))
    B, times = B0.clone().requires_grad_(), times0.clone().requires_grad_()
    Y = expm_multiply(MatrixFree(A), B, times, tol=1e-12)
    got = torch.autograd.grad((W.conj() * Y).real.sum(), (B, times))
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-10)


def test_chebyshev_adjoint_refuses_complex():
    A = _complex_matrix(10, 1).requires_grad_()
    with pytest.raises(ValueError, match="adjoint='chebyshev' supports real A and B only"):
        expm_multiply(A, torch.ones(10, dtype=torch.complex128), 1.0, adjoint="chebyshev")


def test_exhausted_krylov_space_takes_one_exact_step():
    # The case: A = inv(rand(7, 7)), B (7, 3), t = 1, tol 1e-13. Krylov used to
    # take 805 products; with n = 7 the space is whole after 7 blocks.
    rng = np.random.default_rng(1234)
    A, B = scipy.linalg.inv(rng.random((7, 7))), 2 * rng.random((7, 3))
    X, info = expm_multiply(torch.tensor(A), torch.tensor(B), 1.0, tol=1e-13, small="krylov", return_info=True)
    assert info.exhausted and info.orthogonalization == "full"
    assert info.accepted_steps == 1 and info.rejected_steps == 0 and info.matvecs == 7
    expected = scipy.linalg.expm(A) @ B
    assert np.abs(X.numpy() - expected).max() <= 1e-12 * np.abs(expected).max()


def test_invariant_subspace_ends_the_basis_early():
    # B inside the span of the first 3 coordinates of a block-diagonal A (n = 300 > FULL_BELOW).
    generator = torch.Generator().manual_seed(3)
    block = torch.randn(3, 3, dtype=torch.float64, generator=generator)
    rest = torch.randn(297, 297, dtype=torch.float64, generator=generator) / 300**0.5
    A = torch.block_diag(block, rest)
    B = torch.zeros(300, 1, dtype=torch.float64)
    B[:3, 0] = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    X, info = expm_multiply(A, B, 5.0, orth="full", return_info=True)
    assert info.exhausted and info.matvecs <= 4 and info.accepted_steps == 1
    torch.testing.assert_close(X, torch.linalg.matrix_exp(5.0 * A) @ B, rtol=1e-10, atol=1e-10)


def test_small_stored_A_runs_dense_and_says_so():
    A, B = _complex_matrix(20, 2), _complex_matrix(20, 3)[:, :2]
    X, info = expm_multiply(A.to_sparse_csr(), B, TIMES, return_info=True)
    assert info.method == "dense" and info.chosen == "dense: n = 20 <= 128"
    assert _relative_error(X, _reference(A, B, TIMES)) <= 1e-12
    _, kept = expm_multiply(MatrixFree(A), B, TIMES, return_info=True)
    assert kept.method == "krylov" and kept.chosen is None and kept.orthogonalization == "full"
    _, asked = expm_multiply(A, B, TIMES, orth="full", return_info=True)  # a Krylov option: Krylov
    assert asked.method == "krylov"


def test_dense_is_not_chosen_where_its_rounding_misses_tol():
    # float32, ‖tA‖₁ ≈ 240: ε·‖tA‖₁ ≈ 3e-5 > tol / 10.
    A = torch.diag(torch.linspace(-60, 0, 20)) + torch.diag(torch.ones(19), 1)
    _, info = expm_multiply(A, torch.ones(20), 4.0, return_info=True)
    assert info.method == "krylov" and info.chosen is None


def test_stiff_midsize_A_runs_dense():
    n = 300
    A = torch.diag(torch.linspace(-400, 0, n, dtype=torch.float64)) + torch.diag(
        torch.ones(n - 1, dtype=torch.float64), 1
    )
    X, info = expm_multiply(A.to_sparse_csr(), torch.ones(n, dtype=torch.float64), 1.0, return_info=True)
    assert info.method == "dense" and info.chosen == "dense: max|t|·‖A‖₁ = 400 >= n = 300"
    torch.testing.assert_close(X, torch.linalg.matrix_exp(A) @ torch.ones(n, dtype=torch.float64))


def test_unknown_small_option():
    with pytest.raises(ValueError, match="small must be 'auto' or 'krylov'"):
        expm_multiply(torch.eye(3), torch.ones(3), 1.0, small="never")


def test_schrodinger_example_runs_and_matches_the_dense_exponential(tmp_path):
    example = load_script("examples/schrodinger.py")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the example prints no warning of torch's
        rows = example.main(["--grid", "16", "--repeats", "1", "--no-scipy", "--out", str(tmp_path)])
    assert (tmp_path / "schrodinger.png").is_file() and len(rows) == 2
    H, X, Y = example.hamiltonian(16)
    A = (-1j * H).tocsr()
    psi0 = example.packet(X, Y)
    end = example.T_END
    psi = expm_multiply(example.to_torch(A), torch.from_numpy(psi0), end, tol=1e-12).numpy()
    exact = scipy.linalg.expm(end * A.toarray()) @ psi0
    assert np.abs(psi - exact).max() <= 1e-10 * np.abs(exact).max()
    assert abs(np.linalg.norm(psi) - 1) <= 1e-12


@pytest.mark.parametrize("part", ["real", "imag"])
def test_non_finite_entries_of_a_complex_csr_raise(part):
    A = _complex_matrix(12, 3)
    A[4, 5] = complex(float("nan"), 0.5) if part == "real" else complex(0.5, float("inf"))
    B = torch.ones(12, dtype=torch.complex128)
    with pytest.raises(ValueError, match="A contains NaN or inf"):
        expm_multiply(A.to_sparse_csr(), B, 1.0)
    with pytest.raises(ValueError, match="B contains NaN or inf"):
        expm_multiply(_complex_matrix(12, 3), A[4].conj(), 1.0)  # a conjugated view of B
