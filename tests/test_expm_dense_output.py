"""Krylov steps with many output times: chained dense output, the split of offsets into runs, checks and step search.

References: exp(−itH) from the eigendecomposition of a real symmetric H, ``torch.linalg.matrix_exp``
of the whole (n × n) matrix at every time (the non-normal case), and, for the split of
output offsets, an enumeration of every split.
"""
import itertools

import pytest
import torch

from torchflow.expm import expm_multiply
from torchflow.expm.krylov import _PACKING, _chunks

pytestmark = pytest.mark.usefixtures("single_thread")


def _hamiltonian(n, seed, scale):
    """H, real symmetric tridiagonal with spectrum in [0, 5 scale] (a 1-D Schrödinger operator)."""
    generator = torch.Generator().manual_seed(seed)
    potential = torch.rand(n, generator=generator, dtype=torch.float64)
    return scale * (torch.diag(2 + potential) - torch.diag(torch.ones(n - 1, dtype=torch.float64), 1)
                    - torch.diag(torch.ones(n - 1, dtype=torch.float64), -1))


def _unitary_reference(H, B, times):
    """exp(−i t H) B from the eigendecomposition of the real symmetric H."""
    values, vectors = torch.linalg.eigh(H)
    vectors = vectors.to(torch.complex128)
    coefficients = vectors.T @ B
    return torch.stack([vectors @ (torch.exp(-1j * t * values)[:, None] * coefficients) for t in times])


def _packet(n):
    x = torch.linspace(-1, 1, n, dtype=torch.float64)
    psi = torch.exp(-(x / 0.2) ** 2) * torch.exp(1j * 8 * x)
    return (psi / torch.linalg.vector_norm(psi)).to(torch.complex128)[:, None]


def _reference(A, B, times):
    return torch.stack([torch.linalg.matrix_exp(t * A) @ B for t in times])


@pytest.mark.parametrize("kind", ["dense", "csr"])
def test_long_skew_hermitian_sweep_over_many_steps_meets_tol_and_keeps_the_norm(kind):
    # n = 400 > FULL_BELOW: incomplete orthogonalisation; m_max = 24 forces many steps, each
    # with rejected step sizes, the retried longer step and 40 frames split across steps.
    H = _hamiltonian(400, 0, 50.0)
    A = (-1j * H).to(torch.complex128)
    B = _packet(400)
    times = torch.linspace(0, 1.0, 40, dtype=torch.float64)
    operator = A.to_sparse_csr() if kind == "csr" else A
    X, info = expm_multiply(operator, B, times, tol=1e-10, m_max=24, return_info=True, small="krylov")
    reference = _unitary_reference(H, B, times)
    assert info.accepted_steps > 3 and info.rejected_steps > 0
    assert float((X - reference).abs().max()) <= 1e-9
    assert float((torch.linalg.vector_norm(X, dim=1) - 1).abs().max()) <= 1e-9


def test_irregular_times_on_both_sides_of_zero():
    # Distinct increments (no two equal) and both sweeps: the negative sweep writes its
    # outputs at decreasing positions of the result.
    H = _hamiltonian(300, 1, 20.0)
    A = (-1j * H + 0.3 * torch.eye(300, dtype=torch.float64)).to(torch.complex128)  # exp(tA) = e^{0.3t} exp(−itH)
    B = torch.cat([_packet(300), _packet(300).flip(0)], 1)
    times = [-1.1, -0.35, -0.02, 0.0, 0.013, 0.2, 0.5, 0.61, 0.9]
    X = expm_multiply(A, B, times, tol=1e-11, m_max=40, small="krylov")
    reference = torch.exp(0.3 * torch.tensor(times, dtype=torch.float64))[:, None, None] * _unitary_reference(H, B, times)
    assert float((X - reference).abs().max() / reference.abs().max()) <= 1e-10


def test_real_nonnormal_many_frames_in_one_step():
    generator = torch.Generator().manual_seed(3)
    A = torch.randn(200, 200, generator=generator, dtype=torch.float64) / 200**0.5
    A = A + torch.triu(torch.ones(200, 200, dtype=torch.float64), 1) * 0.02  # non-normal
    B = torch.randn(200, 3, generator=generator, dtype=torch.float64)
    times = torch.linspace(0, 2.0, 29, dtype=torch.float64)
    X, info = expm_multiply(A, B, times, tol=1e-12, return_info=True, small="krylov")
    reference = _reference(A, B, times)
    assert float((X - reference).abs().max() / reference.abs().max()) <= 1e-11


def _cost(lengths, split):
    return sum(max(lengths[a:b]) * (b - a + _PACKING) for a, b in split)


def _every_split(q):
    for cuts in itertools.product([False, True], repeat=q - 1):
        bounds = [0] + [i + 1 for i, cut in enumerate(cuts) if cut] + [q]
        yield list(zip(bounds, bounds[1:]))


@pytest.mark.parametrize(
    "lengths",
    [[1], [3, 3, 3], [1, 2, 40, 41, 41], [1, 1, 1, 1, 1, 1, 60, 60], [5, 50, 5, 50, 5, 50, 5],
     [1, 2, 3, 5, 8, 13, 21, 34, 55, 89, 120, 128]],
)
def test_chunks_is_the_cheapest_split(lengths):
    split = _chunks(lengths)
    assert split[0][0] == 0 and split[-1][1] == len(lengths)
    assert all(a < b and b == c for (a, b), (c, _) in zip(split, split[1:] + [(split[-1][1], None)]))
    assert _cost(lengths, split) == min(_cost(lengths, candidate) for candidate in _every_split(len(lengths)))
