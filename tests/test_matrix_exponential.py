"""torchflow.expm.matrix_exponential.matrix_exp against scipy.linalg.expm and exact exponentials."""
import math

import numpy as np
import pytest
import scipy.linalg
import torch

from torchflow.expm.matrix_exponential import _THETAS, matrix_exp

DTYPES = [torch.float64, torch.float32, torch.complex128, torch.complex64]


def _random(n, norm, dtype, seed):
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n))
    if dtype.is_complex:
        M = M + 1j * rng.standard_normal((n, n))
    return M * (norm / np.abs(M).sum(0).max())


def _eps(dtype):
    return torch.finfo(dtype).eps


def _norms(dtype):
    """1-norms inside each degree's interval (just below its θ) and beyond θ_18 (squarings)."""
    thetas = _THETAS[torch.float32 if _eps(dtype) > 1e-10 else torch.float64]
    return [0.9 * theta for theta in thetas] + [0.5 * thetas[0], 7.0, 60.0]


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("n", [2, 6, 31])
def test_every_degree_agrees_with_scipy(dtype, n):
    for index, norm in enumerate(_norms(dtype)):
        M = _random(n, norm, dtype, seed=index)
        exact = scipy.linalg.expm(M)
        A = torch.from_numpy(M).to(dtype)
        result = matrix_exp(A)
        assert result.dtype == dtype and result.shape == (n, n)
        error = np.abs(result.numpy().astype(exact.dtype) - exact).max() / np.abs(exact).max()
        # The input itself is rounded to the dtype: ε·‖A‖ of condition on top of the method's ε.
        assert error <= 40 * _eps(dtype) * max(1.0, norm), f"‖A‖₁ = {norm:g}: error {error:.2e}"


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_rotation_generator_gives_cosine_and_sine(dtype):
    for angle in (1e-9, 0.3, 2.0, 40.0):
        A = torch.tensor([[0.0, -angle], [angle, 0.0]], dtype=dtype)
        exact = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]], dtype=torch.float64)
        error = float((matrix_exp(A).to(torch.complex128) - exact).abs().max())
        assert error <= 20 * _eps(dtype) * max(1.0, angle)


def test_nilpotent_matrix_gives_its_finite_series():
    N = torch.diag(torch.tensor([3.0, -2.0, 5.0], dtype=torch.float64), 1)  # N⁴ = 0
    exact = torch.eye(4, dtype=torch.float64) + N + N @ N / 2 + N @ N @ N / 6
    torch.testing.assert_close(matrix_exp(N), exact, rtol=1e-15, atol=1e-14)


def test_diagonal_matrix_gives_the_exponentials_of_its_entries():
    d = torch.tensor([-30.0, -1.0, 0.0, 1e-3, 2.5, 12.0], dtype=torch.float64)
    torch.testing.assert_close(matrix_exp(torch.diag(d)), torch.diag(d.exp()), rtol=1e-14, atol=0.0)


def test_a_batch_of_mixed_norms_is_each_matrix_on_its_own():
    scales = [0.0, 1e-6, 0.03, 0.25, 1.0, 9.0, 300.0]
    A = torch.stack([torch.from_numpy(_random(5, s, torch.float64, seed=i)) for i, s in enumerate(scales)])
    batch = matrix_exp(A.view(7, 1, 5, 5))
    assert batch.shape == (7, 1, 5, 5)
    for i in range(len(scales)):
        # Same plan, same operations (a single matrix runs on 2-D products, the batch on batched ones).
        torch.testing.assert_close(batch[i, 0], matrix_exp(A[i]), rtol=1e-14, atol=1e-15)
        exact = scipy.linalg.expm(A[i].numpy())
        assert np.abs(batch[i, 0].numpy() - exact).max() <= 1e-13 * max(1.0, scales[i]) * np.abs(exact).max()


def test_inverse_is_the_exponential_of_the_negated_matrix():
    A = torch.from_numpy(_random(20, 15.0, torch.complex128, seed=3))
    product = matrix_exp(A) @ matrix_exp(-A)
    torch.testing.assert_close(product, torch.eye(20, dtype=torch.complex128), rtol=0, atol=1e-10)


def test_small_and_degenerate_shapes():
    assert matrix_exp(torch.zeros(0, 0)).shape == (0, 0)
    assert matrix_exp(torch.zeros(3, 0, 0)).shape == (3, 0, 0)
    torch.testing.assert_close(matrix_exp(torch.tensor([[2.0]], dtype=torch.float64)), torch.tensor([[math.e**2]], dtype=torch.float64))
    torch.testing.assert_close(matrix_exp(torch.zeros(4, 4, dtype=torch.float64)), torch.eye(4, dtype=torch.float64))


def test_non_finite_matrix_gives_nan_and_others_in_its_batch_are_kept():
    A = torch.zeros(2, 3, 3, dtype=torch.float64)
    A[0, 1, 2] = math.inf
    result = matrix_exp(A)
    assert torch.isnan(result[0]).all()
    torch.testing.assert_close(result[1], torch.eye(3, dtype=torch.float64))


@pytest.mark.parametrize("shape", [(3,), (2, 3), (4, 2, 3)])
def test_non_square_input_is_refused(shape):
    with pytest.raises(ValueError, match="square"):
        matrix_exp(torch.zeros(shape))


@pytest.mark.parametrize("norm", [1e-3, 0.02, 0.045])
def test_dense_expm_multiply_is_exact_where_degree_8_serves(norm):
    # ‖tA‖₁ in (θ_4, θ_8] = (3.4e-4, 0.05]: torch 2.13's matrix_exp errs by up to ~1e4 ε here.
    from torchflow import expm_multiply

    M = _random(12, norm, torch.float64, seed=7)
    B = np.random.default_rng(8).standard_normal((12, 2))
    exact = scipy.linalg.expm(M) @ B
    result, info = expm_multiply(torch.from_numpy(M), torch.from_numpy(B), 1.0, method="dense", return_info=True)
    error = np.abs(result.numpy() - exact).max() / np.abs(exact).max()
    assert error <= 20 * _eps(torch.float64), f"error {error:.2e}, estimate {info.error_estimate:.1e}"


def _nonnormal(n, seed):
    """randn(n, n)/√n: ‖A‖₁ ≈ 9 at n = 100, while ‖A²‖₁^{1/2} and ‖A³‖₁^{1/3} are about 3."""
    return np.random.default_rng(seed).standard_normal((n, n)) / np.sqrt(n)


@pytest.mark.parametrize("dtype", [torch.float64, torch.complex128], ids=str)
def test_scaling_from_the_powers_saves_squarings_and_stays_accurate(dtype):
    from torchflow.expm.matrix_exponential import _THETAS, _degree_18, _plan

    M = _nonnormal(100, seed=5) * (1 + 0.5j if dtype.is_complex else 1)
    A = torch.from_numpy(M).to(dtype)
    norm = float(A.abs().sum(0).max())
    degree, squarings = _plan(norm, _THETAS[torch.float64])
    _, lowered = _degree_18(A, squarings, _THETAS[torch.float64][-1])
    assert degree == 5 and lowered[0] <= squarings - 2, (squarings, lowered)
    exact = scipy.linalg.expm(M)
    error = np.abs(matrix_exp(A).numpy() - exact).max() / np.abs(exact).max()
    assert error <= 40 * _eps(dtype)


def test_a_strongly_non_normal_matrix_is_not_overscaled():
    # ‖A‖₁ = 1e4 from one entry of a nilpotent part: α = ‖A²‖^{1/2} ~ 1 keeps the
    # scaling (and the rounding of the squarings) small; exp is known in closed form.
    n = 70
    A = torch.zeros(n, n, dtype=torch.float64)
    A[0, 1] = 1e4
    A[1:, 1:] = torch.from_numpy(_nonnormal(n - 1, seed=2)) * 0.1
    exact = scipy.linalg.expm(A.numpy())
    error = np.abs(matrix_exp(A).numpy() - exact).max() / np.abs(exact).max()
    assert error <= 40 * _eps(torch.float64) * 10


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("n, columns", [(5, 2), (31, 3), (100, 3), (100, 1), (70, 120)])
def test_exponential_times_a_block_agrees_with_the_product(dtype, n, columns):
    from torchflow.expm.matrix_exponential import matrix_exp_times

    rng = np.random.default_rng(n + columns)
    B = rng.standard_normal((n, columns)) + (1j * rng.standard_normal((n, columns)) if dtype.is_complex else 0)
    for norm in (0.01, 0.9, 7.0, 60.0):
        M = _random(n, norm, dtype, seed=n) if n < 64 else _nonnormal(n, seed=1) * norm / 9
        A, right = torch.from_numpy(M).to(dtype), torch.from_numpy(B).to(dtype)
        exact = scipy.linalg.expm(M) @ B
        result = matrix_exp_times(A, right)
        assert result.shape == (n, columns) and result.dtype == dtype
        error = np.abs(result.numpy().astype(exact.dtype) - exact).max() / np.abs(exact).max()
        assert error <= 60 * _eps(dtype) * max(1.0, norm), f"‖A‖₁ = {norm}: error {error:.2e}"


def test_applying_the_polynomial_serves_thin_blocks_of_large_matrices_only():
    from torchflow.expm.matrix_exponential import _applying_is_cheaper

    assert _applying_is_cheaper(1, 100, 3, 2) and _applying_is_cheaper(1, 129, 1, 3)
    assert not _applying_is_cheaper(1, 7, 3, 2)  # every product costs its call: fewer is better
    assert not _applying_is_cheaper(1, 100, 3, 9)  # 512 applications against 9 squarings
    assert not _applying_is_cheaper(1, 100, 100, 2)


def test_a_batch_of_exponentials_times_one_block_is_each_on_its_own():
    from torchflow.expm.matrix_exponential import matrix_exp_column, matrix_exp_times

    scales = [0.0, 0.03, 1.0, 9.0, 300.0]
    A = torch.stack([torch.from_numpy(_nonnormal(80, seed=i)) * s / 9 for i, s in enumerate(scales)])
    B = torch.from_numpy(np.random.default_rng(0).standard_normal((80, 2)))
    batch = matrix_exp_times(A, B)
    assert batch.shape == (5, 80, 2)
    for i in range(len(scales)):
        torch.testing.assert_close(batch[i], matrix_exp_times(A[i], B), rtol=1e-14, atol=1e-15)
        exact = scipy.linalg.expm(A[i].numpy()) @ B.numpy()
        assert np.abs(batch[i].numpy() - exact).max() <= 1e-13 * max(1.0, scales[i]) * np.abs(exact).max()
    torch.testing.assert_close(matrix_exp_column(A), matrix_exp(A)[..., 0], rtol=1e-13, atol=1e-13)


def test_exponential_times_a_block_refuses_mismatched_shapes():
    from torchflow.expm.matrix_exponential import matrix_exp_times

    with pytest.raises(ValueError, match="B must have shape"):
        matrix_exp_times(torch.zeros(4, 4), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="square"):
        matrix_exp_times(torch.zeros(4, 3), torch.zeros(4, 2))
