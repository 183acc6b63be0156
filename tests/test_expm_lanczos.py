"""The Lanczos path of ``"krylov"`` for Hermitian and skew-Hermitian A (``structure=``).

References: ``torch.linalg.matrix_exp`` in float64 / complex128 (values, and gradients by
torch's own autograd through it), scipy's ``expm_multiply``, ``torch.autograd.gradcheck``
(finite differences), unitarity of exp(tA) for skew-Hermitian A, and the Arnoldi path on
the same problem.
"""
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg
import torch

from helpers import MatrixFree
from torchflow.expm import expm_multiply
from torchflow.operators import csr_tensor

pytestmark = pytest.mark.usefixtures("single_thread")

N = 200  # above krylov.FULL_BELOW: the plain three-term recurrence runs
TIMES = [-0.8, 0.0, 0.3, 1.0, 2.5]
TOL = {torch.float64: 1e-10, torch.complex128: 1e-10, torch.float32: 1e-5, torch.complex64: 1e-5}
# Relative error reached (largest entry, against the exact exponential) at TOL, every case below:
# float64 / complex128 ≤ 1e-10 · 10, float32 / complex64 ≤ 1e-5 · 10.
REACHED = {dtype: 10 * tol for dtype, tol in TOL.items()}


def _laplacian_1d(n):
    """The real symmetric second-difference matrix (tridiagonal −1, 2, −1)."""
    main = 2 * torch.ones(n, dtype=torch.float64)
    off = -torch.ones(n - 1, dtype=torch.float64)
    return torch.diag(main) + torch.diag(off, 1) + torch.diag(off, -1)


def _sparse_symmetric(n, seed, complex_values=False):
    """A sparse Hermitian matrix (real symmetric unless complex), spectrum of width about 6."""
    generator = torch.Generator().manual_seed(seed)
    keep = torch.rand(n, n, generator=generator, dtype=torch.float64) < 0.05
    real = torch.randn(n, n, generator=generator, dtype=torch.float64)
    M = torch.where(keep, real, 0.0)
    if complex_values:
        imag = torch.randn(n, n, generator=generator, dtype=torch.float64)
        M = torch.complex(M, torch.where(keep, imag, 0.0))
    H = M + M.mH
    return H * (3 / torch.linalg.matrix_norm(H, 2))


def _case(kind, dtype):
    """(A, B) of the given structure kind in ``dtype``."""
    generator = torch.Generator().manual_seed(7)
    complex_dtype = dtype.is_complex
    if kind == "real-symmetric":  # a diffusion operator, dtype may be real
        A = -2 * _laplacian_1d(N) + _sparse_symmetric(N, 1)
    elif kind == "hermitian":
        A = _sparse_symmetric(N, 2, complex_values=True)
    elif kind == "skew-hermitian":
        A = 1j * _sparse_symmetric(N, 3, complex_values=True)
    else:  # "-iH": H real symmetric, a Schrödinger operator
        A = -1j * (_laplacian_1d(N) * 2 + _sparse_symmetric(N, 4))
    B = torch.randn(N, 2, generator=generator, dtype=torch.float64)
    if complex_dtype:
        B = torch.complex(B, torch.randn(N, 2, generator=generator, dtype=torch.float64))
    return A.to(dtype if A.is_complex() == complex_dtype else torch.promote_types(A.dtype, dtype)), B.to(dtype)


def _reference(A, B, times):
    wide = torch.complex128 if (A.is_complex() or B.is_complex()) else torch.float64
    A, B = A.to(wide), B.to(wide)
    return torch.stack([torch.linalg.matrix_exp(t * A) @ B for t in times])


def _relative_error(X, reference):
    return float((X.to(reference.dtype) - reference).abs().max() / reference.abs().max())


CASES = [
    ("real-symmetric", torch.float64), ("real-symmetric", torch.float32),
    ("real-symmetric", torch.complex128),  # real symmetric A promoted against complex B
    ("hermitian", torch.complex128), ("hermitian", torch.complex64),
    ("skew-hermitian", torch.complex128), ("skew-hermitian", torch.complex64),
    ("-iH", torch.complex128), ("-iH", torch.complex64),
]
EXPECTED = {"real-symmetric": "hermitian", "hermitian": "hermitian", "skew-hermitian": "skew-hermitian",
            "-iH": "skew-hermitian"}


@pytest.mark.parametrize("kind, dtype", CASES)
@pytest.mark.parametrize("layout", ["dense", "csr"])
def test_lanczos_against_the_dense_exponential(kind, dtype, layout):
    A, B = _case(kind, dtype)
    operand = A.to_sparse_csr() if layout == "csr" else A
    X, info = expm_multiply(operand, B, TIMES, tol=TOL[dtype], return_info=True)
    assert info.recurrence == "lanczos" and info.structure == EXPECTED[kind]
    assert X.dtype == B.dtype and X.shape == (len(TIMES), N, 2)
    assert _relative_error(X, _reference(A, B, TIMES)) <= REACHED[dtype]
    assert info.error_estimate <= 10 * TOL[dtype]


@pytest.mark.parametrize("kind", ["real-symmetric", "hermitian", "-iH"])
def test_lanczos_against_scipy(kind):
    A, B = _case(kind, torch.complex128 if kind != "real-symmetric" else torch.float64)
    X, info = expm_multiply(A.to_sparse_csr(), B, torch.linspace(0, 2, 7, dtype=torch.float64), tol=1e-12,
                            return_info=True)
    assert info.recurrence == "lanczos"
    expected = scipy.sparse.linalg.expm_multiply(
        scipy.sparse.csr_matrix(A.numpy()), B.numpy(), start=0, stop=2, num=7, endpoint=True
    )
    assert np.abs(X.numpy() - expected).max() <= 1e-10 * np.abs(expected).max()


@pytest.mark.parametrize("dtype", [torch.complex128, torch.complex64])
def test_skew_hermitian_conserves_the_norm_to_the_tolerance(dtype):
    A, B = _case("-iH", dtype)
    times = torch.linspace(0, 5, 11, dtype=dtype.to_real())
    X = expm_multiply(A.to_sparse_csr(), B, times, tol=TOL[dtype])
    norms = torch.linalg.vector_norm(X.to(torch.complex128), dim=1)
    initial = torch.linalg.vector_norm(B.to(torch.complex128), dim=0)
    assert float(((norms - initial).abs() / initial).max()) <= TOL[dtype]


def test_a_long_schroedinger_step_agrees_with_arnoldi():
    # ‖tA‖ ≈ 260: one step of about 130 blocks, past the loss of orthogonality.
    A, B = _case("-iH", torch.complex128)
    A = 30 * A
    times = torch.linspace(0, 1, 6, dtype=torch.float64)
    X, info = expm_multiply(A.to_sparse_csr(), B, times, tol=1e-12, return_info=True)
    Y, general = expm_multiply(A.to_sparse_csr(), B, times, tol=1e-12, structure="general", return_info=True)
    assert info.recurrence == "lanczos" and general.recurrence == "arnoldi"
    reference = _reference(A, B, times)
    assert _relative_error(X, reference) <= 1e-11 and _relative_error(Y, reference) <= 1e-11


def test_heat_equation_on_a_stiff_laplacian():
    # Real symmetric negative definite, ‖tA‖₁ = 4000: the decay kills the high modes.
    A = -(1000.0 * _laplacian_1d(N)).to_sparse_csr()
    B = torch.sin(torch.linspace(0, 3, N, dtype=torch.float64))[:, None]
    times = [0.01, 0.1, 0.2, 0.5, 1.0]
    X, info = expm_multiply(A, B, times, tol=1e-10, return_info=True)
    assert info.recurrence == "lanczos"
    assert _relative_error(X, _reference(A.to_dense(), B, times)) <= 1e-9


def test_small_n_reorthogonalises_and_is_exact_after_n_blocks():
    A, B = _case("hermitian", torch.complex128)
    A, B = A[:60, :60].contiguous(), B[:60]
    X, info = expm_multiply(A, B, 30.0, tol=1e-13, small="krylov", return_info=True)
    assert info.recurrence == "lanczos" and info.orthogonalization == "full" and info.exhausted
    assert info.matvecs == 60 and info.accepted_steps == 1
    assert _relative_error(X, _reference(A, B, [30.0])[0]) <= 1e-12


@pytest.mark.parametrize("orth", ["full", "incomplete"])
def test_orth_options_on_the_lanczos_path(orth):
    A, B = _case("skew-hermitian", torch.complex128)
    X, info = expm_multiply(A, B, TIMES, tol=1e-10, orth=orth, return_info=True)
    assert info.recurrence == "lanczos" and info.orthogonalization == orth
    assert _relative_error(X, _reference(A, B, TIMES)) <= 1e-9


def test_auto_detection():
    H = _sparse_symmetric(N, 5)
    B = torch.ones(N, dtype=torch.float64)
    cases = {
        "hermitian": [H, H.to_sparse_csr(), _sparse_symmetric(N, 6, True).to_sparse_csr()],
        "skew-hermitian": [
            (-1j * H).to_sparse_csr(), 1j * _sparse_symmetric(N, 6, True),
            # both parts stored: a real skew-symmetric part plus i times a symmetric one
            (torch.triu(H, 1) - torch.triu(H, 1).T + 1j * H).to_sparse_csr(),
        ],
    }
    unsymmetric = H.clone()
    unsymmetric[3, 7] += 1e-12  # symmetric only up to rounding: general
    generator = torch.Generator().manual_seed(0)
    cases["general"] = [
        torch.randn(N, N, dtype=torch.float64, generator=generator), unsymmetric, unsymmetric.to_sparse_csr(),
        torch.triu(H).to_sparse_csr(),  # pattern not symmetric
        (torch.triu(H, 1) - torch.triu(H, 1).T).to_sparse_csr(),  # real skew-symmetric, real B
        ((1 + 1j) * H).to_sparse_csr(),  # complex symmetric: a_ij = a_ji, not their conjugates
        # Hermitian (H + iS, S skew) but for an imaginary diagonal
        (H + 1j * (torch.triu(H, 1) - torch.triu(H, 1).T) + 1j * torch.eye(N, dtype=torch.float64)).to_sparse_csr(),
        MatrixFree(H),
    ]
    for expected, matrices in cases.items():
        for A in matrices:
            operand_B = B.to(torch.complex128) if getattr(A, "dtype", torch.float64).is_complex else B
            _, info = expm_multiply(A, operand_B, 0.5, return_info=True)
            assert info.structure == expected, (expected, A)
            assert info.recurrence == ("arnoldi" if expected == "general" else "lanczos")


def test_real_skew_symmetric_runs_lanczos_only_with_complex_B():
    S = torch.triu(_sparse_symmetric(N, 8), 1)
    A = (S - S.T).to_sparse_csr()
    B = torch.randn(N, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    _, real = expm_multiply(A, B, 1.0, return_info=True)
    X, promoted = expm_multiply(A, B.to(torch.complex128), 1.0, tol=1e-10, return_info=True)
    assert real.structure == "general" and promoted.structure == "skew-hermitian"
    assert _relative_error(X, _reference(A.to_dense(), B.to(torch.complex128), [1.0])[0]) <= 1e-9


def test_declared_structure_on_a_matrix_free_operator():
    A, B = _case("-iH", torch.complex128)
    X, info = expm_multiply(MatrixFree(A), B, TIMES, tol=1e-10, structure="skew-hermitian", return_info=True)
    assert info.recurrence == "lanczos"
    assert _relative_error(X, _reference(A, B, TIMES)) <= 1e-9


def test_general_structure_runs_arnoldi_on_a_hermitian_matrix():
    A, B = _case("hermitian", torch.complex128)
    _, info = expm_multiply(A, B, 1.0, structure="general", return_info=True)
    assert info.recurrence == "arnoldi" and info.structure == "general"


def test_bad_structure_values_raise():
    A, B = _case("real-symmetric", torch.float64)
    with pytest.raises(ValueError, match="unknown structure 'symmetric'"):
        expm_multiply(A, B, 1.0, structure="symmetric")
    with pytest.raises(ValueError, match="unknown structure"):
        expm_multiply(A, B, 1.0, method="taylor", structure=None)
    with pytest.raises(ValueError, match="skew-hermitian' needs complex A or B"):
        expm_multiply(A, B, 1.0, structure="skew-hermitian")


def _loss(X, weights):
    return ((X.real if X.is_complex() else X) * weights).sum()


@pytest.mark.parametrize("kind, dtype", [("real-symmetric", torch.float64), ("-iH", torch.complex128)])
@pytest.mark.parametrize("layout", ["dense", "csr"])
def test_gradients_match_matrix_exp(kind, dtype, layout):
    A, B = _case(kind, dtype)
    A, B = A[:150, :150].contiguous(), B[:150]  # n > FULL_BELOW: the three-term recurrence
    times = [0.4, 1.0]
    weights = torch.randn((len(times),) + tuple(B.shape), dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    if layout == "csr":
        pattern = A.to_sparse_csr()
        values = pattern.values().clone().requires_grad_()
        operand = csr_tensor(pattern.crow_indices(), pattern.col_indices(), values, A.shape)
    else:
        values = A.clone().requires_grad_()
        operand = values
    B_grad = B.clone().requires_grad_()
    X, info = expm_multiply(operand, B_grad, times, tol=1e-12, adjoint="solver", return_info=True)
    assert info.recurrence == "lanczos"
    _loss(X, weights).backward()

    dense = A.clone().requires_grad_()
    B_ref = B.clone().requires_grad_()
    Y = _reference(dense, B_ref, times)
    _loss(Y, weights).backward()
    expected_A = dense.grad
    if layout == "csr":  # the gradient on the pattern, in CSR order
        rows, cols = (A != 0).nonzero(as_tuple=True)
        expected_A = dense.grad[rows, cols]
    got_A = values.grad
    scale = float(expected_A.abs().max())
    assert float((got_A - expected_A).abs().max()) <= 1e-8 * scale
    assert float((B_grad.grad - B_ref.grad).abs().max()) <= 1e-8 * float(B_ref.grad.abs().max())


@pytest.mark.parametrize("structure, dtype", [("hermitian", torch.float64), ("skew-hermitian", torch.complex128)])
def test_gradcheck_on_the_lanczos_path(structure, dtype):
    # n > FULL_BELOW with a structured A built from free parameters P: A = P + Pᴴ or i(P + Pᴴ).
    n = 130
    generator = torch.Generator().manual_seed(4)
    P = (torch.randn(n, n, dtype=dtype, generator=generator) / (4 * n**0.5)).requires_grad_()
    B = torch.randn(n, 1, dtype=dtype, generator=generator).requires_grad_()

    def f(P, B):
        A = P + P.mH if structure == "hermitian" else 1j * (P + P.mH)
        X, info = expm_multiply(A, B, [0.5, 1.0], tol=1e-12, structure=structure, return_info=True)
        assert info.recurrence == "lanczos"
        return X

    assert torch.autograd.gradcheck(f, (P, B), eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)


@pytest.mark.parametrize("kind", ["real-symmetric", "-iH"])
def test_columns_of_different_scales_meet_their_own_tolerance(kind):
    # Weighted inner product (columns 1 and 1e-6 apart): each column relative to its own norm.
    A, B = _case(kind, torch.complex128 if kind == "-iH" else torch.float64)
    B = B * torch.tensor([1.0, 1e-6], dtype=torch.float64)
    X, info = expm_multiply(A.to_sparse_csr(), B, TIMES, tol=1e-10, return_info=True)
    assert info.recurrence == "lanczos"
    reference = _reference(A, B, TIMES)
    for c in range(2):
        assert _relative_error(X[..., c], reference[..., c]) <= 1e-9


def test_diagonal_and_identity_matrices_take_the_lanczos_path():
    diagonal = torch.diag(torch.linspace(-2, 1, N, dtype=torch.float64))
    B = torch.ones(N, 1, dtype=torch.float64)
    for A in (diagonal, diagonal.to_sparse_csr(), torch.eye(N, dtype=torch.float64).to_sparse_csr()):
        X, info = expm_multiply(A, B, TIMES, tol=1e-12, return_info=True)
        assert info.structure == "hermitian"
        assert _relative_error(X, _reference(A.to_dense(), B, TIMES)) <= 1e-11

