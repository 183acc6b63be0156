"""Krylov steps with many output times: chained dense output, the basis segments of the outputs, checks and step search.

References: exp(−itH) from the eigendecomposition of a real symmetric H, ``torch.linalg.matrix_exp``
of the whole (n × n) matrix at every time (the non-normal case), and, for the split of the
outputs into basis segments, an enumeration of every split.
"""
import itertools

import pytest
import torch

from torchflow.expm import expm_multiply
from torchflow.expm.krylov import _segments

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


def _cost(bounds, segments, segment_cost):
    return sum((len(bounds) - first) * (upper - lower + segment_cost) for first, lower, upper in segments)


def _every_segmentation(bounds):
    """Every split of the outputs into runs (c_j ≥ 1 cuts anywhere), as (c_j, U_{j−1}, U_j)."""
    q = len(bounds)
    for chosen in itertools.product([False, True], repeat=q - 1):
        cuts = [0] + [i + 1 for i, cut in enumerate(chosen) if cut]
        uppers = [bounds[c - 1] for c in cuts[1:]] + [bounds[-1]]
        yield list(zip(cuts, [0] + uppers[:-1], uppers))


@pytest.mark.parametrize(
    "bounds",
    [[1], [3, 3, 3], [1, 2, 40, 41, 41], [1, 1, 1, 1, 1, 1, 60, 60], [5, 50, 50, 50, 50, 50, 50],
     [1, 2, 3, 5, 8, 13, 21, 34, 55, 89, 120, 128], [7, 9, 11, 13, 14, 16, 17, 19, 21, 22, 24, 25, 27, 28]],
)
@pytest.mark.parametrize("segment_cost", [0, 4])
def test_segments_are_the_cheapest_split(bounds, segment_cost):
    segments = _segments(bounds, segment_cost)
    # A cover: the first run starts at output 0 with block 0, each run starts where the last ended.
    assert segments[0][:2] == (0, 0) and segments[-1][2] == bounds[-1]
    assert all(a[0] < b[0] and a[2] == b[1] for a, b in zip(segments, segments[1:]))
    # Every output gets at least the blocks it needs: all segments starting at or before it.
    for i, needed in enumerate(bounds):
        assert max(upper for first, _, upper in segments if first <= i) >= needed
    best = min(_cost(bounds, candidate, segment_cost) for candidate in _every_segmentation(bounds))
    assert _cost(bounds, segments, segment_cost) == best
    if segment_cost == 0:
        # Free segments: no output combines a block it does not need.
        assert len(segments) == len(set(bounds))


@pytest.mark.parametrize("case", ["real", "complex", "float32 samples", "both sweeps"])
def test_outputs_combined_in_column_tiles_match_the_reference(case, monkeypatch):
    # A budget of 4 kB makes every step's outputs too large for it: column tiles of
    # 1024 entries (2 per block here) with merged segments, the path of |V| ≥ 10⁵ meshes.
    from torchflow.expm import krylov

    generator = torch.Generator().manual_seed(5)
    times = torch.linspace(-1.0, 1.5, 11, dtype=torch.float64) if case == "both sweeps" else torch.linspace(0, 1.5, 13, dtype=torch.float64)
    if case == "complex":
        H = _hamiltonian(700, 2, 10.0)
        A, B = (-1j * H).to(torch.complex128).to_sparse_csr(), torch.cat([_packet(700), _packet(700).flip(0)], 1)
        reference = _unitary_reference(H, B, times)
    else:
        n = 400
        dense = 3.0 * torch.diag(torch.ones(n - 1, dtype=torch.float64), 1) - torch.diag(torch.ones(n - 1, dtype=torch.float64), -1)
        dense = dense + torch.diag(torch.rand(n, generator=generator, dtype=torch.float64)) - 2 * torch.eye(n, dtype=torch.float64)
        A, B = dense.to_sparse_csr(), torch.randn(n, 3, generator=generator, dtype=torch.float64)
        reference = _reference(dense, B, times)
    kwargs = dict(tol=1e-11, m_max=40)
    untiled = expm_multiply(A, B, times, **kwargs)
    monkeypatch.setattr(krylov, "_SEGMENTED_BYTES", 4096)
    if case == "float32 samples":
        tiled = torch.empty(untiled.shape, dtype=torch.float32)
        expm_multiply(A, B, times, out=tiled, **kwargs)
        torch.testing.assert_close(tiled, untiled.float(), rtol=2**-23, atol=1e-30)
        return
    tiled = expm_multiply(A, B, times, **kwargs)
    scale = reference.abs().max()
    assert float((tiled - reference).abs().max() / scale) <= 1e-10
    # The tiles and merged segments change which blocks reach early outputs, not the value.
    assert float((tiled - untiled).abs().max() / scale) <= 1e-11
