"""The first Krylov basis of a sweep built in the rows of the output it then fills.

Reference: periodic 1-D central-difference advection and diffusion, circulant matrices whose
exponentials are exact through the FFT. Every path (basis in the output, moved out after
four blocks, moved out when full, later steps in a buffer of their own) must give what the
pooled basis gives, with the same steps.
"""
import math

import pytest
import torch

from torchflow.expm import expm_multiply, krylov, workspace

pytestmark = pytest.mark.usefixtures("single_thread")

N = 2**15
H = 1.0 / N


def _circulant(kind):
    index = torch.arange(N)
    after, before = (index + 1) % N, (index - 1) % N
    if kind == "advection":  # (u_{i+1} − u_{i−1}) / 2h: skew-symmetric
        columns, values = [after, before], [0.5 / H, -0.5 / H]
    else:  # (u_{i+1} − 2u_i + u_{i−1}) / h²: symmetric, Lanczos
        columns, values = [after, before, index], [1 / H**2, 1 / H**2, -2 / H**2]
    rows = torch.cat([index] * len(columns))
    entries = torch.cat([torch.full((N,), value, dtype=torch.float64) for value in values])
    return torch.sparse_coo_tensor(torch.stack([rows, torch.cat(columns)]), entries, (N, N), check_invariants=False).coalesce().to_sparse_csr()


def _exact(kind, B, times):
    theta = 2 * math.pi * torch.arange(N, dtype=torch.float64) / N
    eigenvalues = 1j * torch.sin(theta) / H if kind == "advection" else (2 * torch.cos(theta) - 2) / H**2
    spectrum = torch.fft.fft(B.to(torch.complex128), dim=0)
    return torch.stack([torch.fft.ifft(torch.exp(float(t) * eigenvalues)[:, None] * spectrum, dim=0).real for t in times])


def _blocks():
    return torch.randn(N, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))


def _twice(A, B, times, **options):
    """The call on an empty pool, then again with the basis it left pooled (if any)."""
    workspace.release_workspace()
    first = expm_multiply(A, B, times, return_info=True, **options)
    pooled = workspace.largest_pooled_bytes(torch.float64, torch.device("cpu"))
    if not pooled:
        # Nothing left pooled: the same call again on a pooled buffer, so on the plain path.
        workspace.give(torch.empty(129 * N * 3, dtype=torch.float64))
    again = expm_multiply(A, B, times, return_info=True, **options)
    workspace.release_workspace()
    return first, again, pooled


@pytest.fixture
def moves(monkeypatch):
    """The basis size at each move out of the output rows."""
    sizes = []
    leave = krylov._Stepper._leave_output

    def spy(self):
        sizes.append(self.arnoldi.size)
        return leave(self)

    monkeypatch.setattr(krylov._Stepper, "_leave_output", spy)
    return sizes


def test_a_basis_that_fits_is_built_in_the_output_and_leaves_nothing_pooled(moves):
    A, B = _circulant("advection"), _blocks()
    times = torch.linspace(0, 2e-4, 30, dtype=torch.float64)
    (result, info), (plain, plain_info), pooled = _twice(A, B, times)
    assert info.basis_in_output and not plain_info.basis_in_output
    assert pooled == 0 and moves == []
    assert info.krylov_sizes == plain_info.krylov_sizes and len(info.krylov_sizes) == 1
    torch.testing.assert_close(result, _exact("advection", B, times), rtol=0, atol=1e-7 * float(B.abs().max()))
    torch.testing.assert_close(result, plain, rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("kind, t_max", [("advection", 0.01), ("diffusion", 1e-7)])
def test_a_basis_foreseen_not_to_fit_moves_out_after_a_few_blocks(moves, kind, t_max):
    A, B = _circulant(kind), _blocks()
    times = torch.linspace(0, t_max, 30, dtype=torch.float64)
    (result, info), (plain, plain_info), pooled = _twice(A, B, times)
    assert moves == [krylov._FORESEE_AT] and pooled > 0
    assert not info.basis_in_output and info.recurrence == ("arnoldi" if kind == "advection" else "lanczos")
    assert info.krylov_sizes == plain_info.krylov_sizes and info.matvecs == plain_info.matvecs
    # The moved recurrence goes on exactly where it was.
    assert torch.equal(result, plain)
    torch.testing.assert_close(result, _exact(kind, B, times), rtol=0, atol=1e-7 * float(B.abs().max()))


def test_a_basis_that_outgrows_the_rows_moves_out_when_full(moves):
    # 16 times: 15 output rows, room for 14 blocks; h‖H_8‖₁ ≈ 8 stays below that, the step needs 21.
    A, B = _circulant("advection"), _blocks()
    times = torch.linspace(0, 2e-4, 16, dtype=torch.float64)
    (result, info), (plain, plain_info), _ = _twice(A, B, times)
    assert moves == [14]
    assert info.krylov_sizes == plain_info.krylov_sizes == [21]
    assert torch.equal(result, plain)
    torch.testing.assert_close(result, _exact("advection", B, times), rtol=0, atol=1e-7 * float(B.abs().max()))


def test_steps_after_a_first_one_in_the_output_take_a_buffer_of_their_own(moves):
    # m_max = 8 leaves nowhere to move to: the first step is shortened in the output rows.
    A, B = _circulant("advection"), _blocks()
    times = torch.linspace(0, 1e-3, 30, dtype=torch.float64)
    (result, info), (plain, plain_info), pooled = _twice(A, B, times, m_max=8)
    assert moves == [] and pooled > 0 and not info.basis_in_output
    assert len(info.krylov_sizes) > 1 and info.krylov_sizes == plain_info.krylov_sizes
    torch.testing.assert_close(result, plain, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(result, _exact("advection", B, times), rtol=0, atol=1e-7 * float(B.abs().max()))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["same dtype", "float32 samples"])
def test_a_caller_out_holds_the_basis_only_in_the_working_dtype(dtype):
    A, B = _circulant("advection"), _blocks()
    times = torch.linspace(0, 2e-4, 30, dtype=torch.float64)
    out = torch.full((30, N, 3), float("nan"), dtype=dtype)
    workspace.release_workspace()
    result, info = expm_multiply(A, B, times, out=out, return_info=True)
    workspace.release_workspace()
    assert result.data_ptr() == out.data_ptr()
    assert info.basis_in_output == (dtype == torch.float64)
    tolerance = 1e-7 if dtype == torch.float64 else 1e-6
    torch.testing.assert_close(out.double(), _exact("advection", B, times), rtol=0, atol=tolerance * float(B.abs().max()))


def test_both_sweeps_of_a_two_sided_grid():
    A, B = _circulant("advection"), _blocks()
    times = torch.linspace(-2e-4, 2e-4, 31, dtype=torch.float64)
    workspace.release_workspace()
    result = expm_multiply(A, B, times)
    workspace.release_workspace()
    torch.testing.assert_close(result, _exact("advection", B, times), rtol=0, atol=1e-7 * float(B.abs().max()))


def test_the_gradient_of_a_call_whose_basis_would_fit_the_output():
    # The adjoint keeps the forward basis: it is never built in the output. ∂/∂B Σ_i ⟨W_i, exp(t_i A) B⟩
    # = Σ_i exp(t_i Aᵀ) W_i = Σ_i exp(−t_i A) W_i for the skew-symmetric A.
    A, B = _circulant("advection"), _blocks().requires_grad_()
    times = torch.linspace(0, 2e-4, 30, dtype=torch.float64)
    weights = torch.randn(30, N, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    workspace.release_workspace()
    result = expm_multiply(A, B, times)
    (gradient,) = torch.autograd.grad((result * weights).sum(), B)
    workspace.release_workspace()
    expected = sum(_exact("advection", weights[i], -times[i : i + 1])[0] for i in range(30))
    B = B.detach()
    torch.testing.assert_close(result.detach(), _exact("advection", B, times), rtol=0, atol=1e-7 * float(B.abs().max()))
    torch.testing.assert_close(gradient, expected, rtol=0, atol=1e-6 * float(expected.abs().max()))
