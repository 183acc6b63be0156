r"""The Chebyshev adjoint: gradients of exp(t_i A) B by a transposed three-term recurrence.

With the field of values of A in a box (:func:`field_of_values_box`), an ellipse around
it with foci c ± γ (or c ± iγ) and M = (A − cI)/γ,

    exp(tA) ≈ p_t(A) = Σ_{j<d} a_j(t) Q_j(M),   Q_0 = I, Q_1 = M, Q_{j+1} = 2 M Q_j + σ Q_{j−1},

with ‖p_t(A) − exp(tA)‖₂ ≤ tol for every t_i (Crouzeix–Palencia; degree d from
:func:`plan`). The loss Σ_i ⟨G_i, p_{t_i}(A) B⟩ is differentiated exactly by running the
recurrence backwards (R_j = Σ_i a_j(t_i) G_i):

    Q̄_j = R_j + 2 Mᵀ Q̄_{j+1} + σ Q̄_{j+2},   ∂B = Q̄_0,
    ∂A = (1/γ) [2 Σ_{j≥2} Q̄_j Q_{j−1}ᵀ + Q̄_1 Q_0ᵀ]   (on A's pattern for a CSR A):

2d products whatever the number of outputs with a gradient; memory d + 3·``CHUNK``
blocks of n × k. Derivation and bounds: docs/EXPM.md.
"""
import math
from dataclasses import dataclass

import numpy as np
import scipy.special
import torch

from ..sparse import csr_rows, mm_into
from . import workspace

CROUZEIX = 1 + math.sqrt(2)
# Blocks per GEMM of R_j and per sampled product of ∂A.
CHUNK = 24
# ``adjoint="auto"`` uses this adjoint up to this degree (memory: d + 3·CHUNK blocks).
DEGREE_MAX = 256
# Terms of the series the plan looks at: no degree beyond this is ever planned.
SERIES_MAX = 1024
# Focal half-lengths γ tried, as multiples of the longer half-side of the rectangle.
_FOCI = np.linspace(1.0, 2.0, 11)
# Widenings η tried for the derivative bound, as fractions of the longer half-side.
_WIDENINGS = (0.01, 0.02, 0.05, 0.1)


@dataclass
class FieldOfValuesBox:
    """A rectangle [real_low, real_high] × [−imaginary, imaginary] ⊇ W(A) = {x*Ax : ‖x‖ = 1}."""

    real_low: float
    real_high: float
    imaginary: float


def field_of_values_box(A, transposed):
    """A box around W(A): Re W(A) = [λ_min(S), λ_max(S)] and |Im W(A)| ≤ ρ(K) for
    S = (A + Aᵀ)/2, K = (A − Aᵀ)/2 (A real), each bounded by Gershgorin's discs.

    Parameters
    ----------
    A : (n, n) sparse CSR or dense tensor
    transposed : (n, n) tensor
        Aᵀ in the same layout (CSR with sorted indices for a CSR A).

    Returns
    -------
    FieldOfValuesBox
        For a CSR A whose pattern is symmetric the entries of A and Aᵀ align and the
        bounds cost O(nnz); otherwise the two parts are formed by one sparse sum.
    """
    n = A.shape[0]
    if A.layout == torch.strided:
        symmetric, skew = (A + transposed) / 2, (A - transposed) / 2
        diagonal = torch.diagonal(symmetric)
        radius = symmetric.abs().sum(1) - diagonal.abs()
        imaginary = skew.abs().sum(1).max()
    else:
        if torch.equal(A.crow_indices(), transposed.crow_indices()) and torch.equal(
            A.col_indices(), transposed.col_indices()
        ):
            pattern = torch.stack([csr_rows(A.crow_indices()), A.col_indices()])
            symmetric = (pattern, (A.values() + transposed.values()) / 2)
            skew = (pattern, (A.values() - transposed.values()) / 2)
        else:
            A_coo, transposed_coo = A.to_sparse_coo(), transposed.to_sparse_coo()
            summed, difference = (A_coo + transposed_coo).coalesce(), (A_coo - transposed_coo).coalesce()
            symmetric = (summed.indices(), summed.values() / 2)
            skew = (difference.indices(), difference.values() / 2)
        (rows, cols), values = symmetric
        zero = values.new_zeros(n)
        on_diagonal = rows == cols
        diagonal = zero.index_add(0, rows, torch.where(on_diagonal, values, 0.0))
        radius = zero.index_add(0, rows, torch.where(on_diagonal, 0.0, values.abs()))
        (rows, _), values = skew
        imaginary = zero.index_add(0, rows, values.abs()).max()
    return FieldOfValuesBox(float((diagonal - radius).min()), float((diagonal + radius).max()), float(imaginary))


@dataclass
class ChebyshevPlan:
    """The approximant p_t(A) = Σ_{j<degree} a_j(t) Q_j((A − center·I)/focus).

    ``orientation`` is "imaginary" (foci center ± i·focus, σ = +1) or "real" (foci
    center ± focus, σ = −1); ``bound`` is (1 + √2) max_i τ(t_i), the bound on
    ‖p_t(A) − exp(tA)‖₂ it was planned for.
    """

    orientation: str
    center: float
    focus: float
    degree: int
    bound: float

    @property
    def sign(self):
        """σ of the recurrence Q_{j+1} = 2 M Q_j + σ Q_{j−1}."""
        return 1.0 if self.orientation == "imaginary" else -1.0

    def coefficients(self, times):
        """a_j(t_i): (len(times), degree) float64 ndarray."""
        return _coefficients(self.orientation, self.center, self.focus, np.asarray(times, dtype=np.float64), self.degree)


def _coefficients(orientation, center, focus, times, count):
    orders = np.arange(count)[None, :]
    arguments = (times * focus)[:, None]
    if orientation == "imaginary":
        values = scipy.special.jv(orders, arguments) * np.exp(times * center)[:, None]
    else:
        # I_j(x) e^{-|x|} (ive) keeps e^{tc} I_j(tγ) finite when both factors are huge;
        # I_j(−x) = (−1)^j I_j(x).
        scaled = scipy.special.ive(orders, np.abs(arguments)) * np.where(arguments < 0, (-1.0) ** orders, 1.0)
        values = scaled * np.exp(times * center + np.abs(times) * focus)[:, None]
    values[:, 1:] *= 2
    return values


def _radius(orientation, focus, half_real, half_imaginary):
    """r of the ellipse with foci ±focus (real) or ±i·focus that passes through the corner."""
    along, across = (half_imaginary, half_real) if orientation == "imaginary" else (half_real, half_imaginary)
    distances = math.hypot(across, along - focus) + math.hypot(across, along + focus)
    s = distances / focus
    return (s + math.sqrt(max(s * s - 4, 0.0))) / 2


def _magnitudes(orientation, center, focus, radius, times):
    """|a_j(t_i)| for j < count, enough terms that Σ_j |a_j| r^j has passed its peak and
    fallen to 1e-18 of it; None beyond SERIES_MAX terms."""
    count = 64
    while count <= SERIES_MAX:
        magnitudes = np.abs(_coefficients(orientation, center, focus, times, count))
        terms = (magnitudes * radius ** np.arange(count)).max(0)
        if int(np.argmax(terms)) < count - 1 and terms[-1] <= 1e-18 * terms.max():
            return magnitudes
        count *= 2
    return None


def _degree(magnitudes, radius, target):
    """(d, tail): the smallest d ≥ 2 with max_i Σ_{j≥d} |a_j(t_i)| r^j ≤ target, or (None, None)."""
    terms = magnitudes * radius ** np.arange(magnitudes.shape[1])
    tails = np.cumsum(terms[:, ::-1], axis=1)[:, ::-1].max(0)  # tails[j] = max_i Σ_{l≥j}
    meeting = np.nonzero(tails <= target)[0]
    if not len(meeting):
        return None, None
    degree = max(int(meeting[0]), 2)
    return degree, float(tails[degree])


def plan(box, times, tol, with_matrix):
    """The cheapest :class:`ChebyshevPlan` that meets ``tol`` for ∂B (and ∂A), or None.

    Parameters
    ----------
    box : FieldOfValuesBox
    times : sequence of float
        The output times that carry a gradient.
    tol : float
    with_matrix : bool
        Whether ∂A is wanted (then the derivative bound on a widened rectangle applies).

    Returns
    -------
    ChebyshevPlan or None
        None when no degree up to SERIES_MAX meets the bound.

    The search over the foci γ and widenings η uses the extreme times (largest and most
    negative, whose series are the longest); the chosen plan is then checked on all.
    """
    times = np.asarray(times, dtype=np.float64)
    center = (box.real_low + box.real_high) / 2
    half_real = (box.real_high - box.real_low) / 2
    half_imaginary = box.imaginary
    # A negligible centre is dropped (and the rectangle widened by it): one pass less per product.
    if abs(center) <= 1e-3 * max(half_real, half_imaginary):
        half_real += abs(center)
        center = 0.0
    span = float(np.abs(times).max()) if len(times) else 0.0
    if span == 0:
        return ChebyshevPlan("imaginary", center, 1.0, 1, 0.0)  # p_0 = I = exp(0·A), exactly
    # Foci and widenings scale with the rectangle, but not below 1/max|t|: a rectangle that
    # small (A = cI at the extreme) still needs a widening of that order for ∂A.
    side = max(half_real, half_imaginary, 1 / span)
    orientation = "imaginary" if half_imaginary >= half_real else "real"
    extremes = np.unique([times.max(), times.min()])
    widenings = [w * side for w in _WIDENINGS] if with_matrix else []

    def degree_for(focus, sample):
        radius = _radius(orientation, focus, half_real, half_imaginary)
        wide = [_radius(orientation, focus, half_real + eta, half_imaginary + eta) for eta in widenings]
        magnitudes = _magnitudes(orientation, center, focus, max([radius] + wide), sample)
        if magnitudes is None:
            return None, None
        degree, tail = _degree(magnitudes, radius, tol / CROUZEIX)
        if degree is None:
            return None, None
        if widenings:
            # ‖L‖ ≤ (1 + √2) τ_η / (2η), relative to the gradient's scale max|t|.
            found = [_degree(magnitudes, r, tol * 2 * eta * span / CROUZEIX)[0] for eta, r in zip(widenings, wide)]
            found = [d for d in found if d is not None]
            if not found:
                return None, None
            degree = max(degree, min(found))
        return degree, tail

    best = None
    for focus in _FOCI * side:
        degree, _ = degree_for(focus, extremes)
        if degree is not None and (best is None or degree < best[0]):
            best = (degree, focus)
    if best is None:
        return None
    focus = best[1]
    degree, tail = degree_for(focus, times)
    if degree is None:
        return None
    return ChebyshevPlan(orientation, center, float(focus), degree, CROUZEIX * tail)


def chebyshev_adjoint(adjoint, chebyshev, B, G, times):
    """∂B = Σ_i p_{t_i}(Aᵀ) G_i, and ∂A of Σ_i ⟨G_i, p_{t_i}(A) B⟩ added to ``adjoint.grad``.

    Parameters
    ----------
    adjoint : AdjointOperator
        A, Aᵀ (stored: CSR or dense) and the ∂A accumulator (if ``adjoint.with_matrix``).
    chebyshev : ChebyshevPlan
    B : (n, k) tensor
    G : (q, n, k) tensor
        The output gradients that are not zero.
    times : sequence of q floats
        Their times.

    Returns
    -------
    (n, k) tensor
        ∂B.
    """
    n, k = B.shape
    degree = chebyshev.degree
    center, scale, sign = chebyshev.center, 1.0 / chebyshev.focus, chebyshev.sign
    coefficients = torch.as_tensor(chebyshev.coefficients(times).T, dtype=B.dtype, device=B.device)  # (d, q)
    sources = G.reshape(len(G), n * k)
    A, transposed = adjoint.operator.product_matrix, adjoint.transposed_operator.product_matrix
    block = n * k
    # Q_j B (j ≤ d − 2, the right factors of ∂A), and one buffer for the chunk of Q̄ (with
    # two carried blocks) and the two operands of the sampled product.
    work = workspace.take(((3 if adjoint.with_matrix else 1) * CHUNK + 2) * block, B.dtype, B.device)
    kept = workspace.take(degree * block, B.dtype, B.device, replace=True) if adjoint.with_matrix else None
    Q = None if kept is None else kept[: degree * block].view(degree, n, k)
    try:
        if Q is not None:
            Q[0] = B
            for j in range(degree - 2):
                _advance(A, Q[j], Q[j - 1] if j else None, Q[j + 1], center, scale, sign)
        # Q̄ runs down in chunks [low, high); slots hold Q̄_low … Q̄_{high−1} and, after
        # them, Q̄_high and Q̄_{high+1} carried over from the chunk above.
        slots = work[: (CHUNK + 2) * block].view(CHUNK + 2, n, k)
        operands = work[(CHUNK + 2) * block:]
        slots[CHUNK:].zero_()
        for high in range(degree, 0, -CHUNK):
            low = max(0, high - CHUNK)
            count = high - low
            if count < CHUNK:
                slots[count:count + 2] = slots[CHUNK:CHUNK + 2].clone()
            torch.mm(coefficients[low:high], sources, out=slots[:count].view(count, block))
            for j in range(high - 1, low - 1, -1):
                here, above, above2 = slots[j - low], slots[j - low + 1], slots[j - low + 2]
                here.add_(above2, alpha=sign)
                if j < degree - 1:
                    factor = (2 if j else 1) * scale
                    here.addmm_(transposed, above, alpha=factor)
                    if center:
                        here.add_(above, alpha=-center * factor)
            first = max(low, 1)
            if Q is not None and first < high:
                _add_pairs(adjoint, slots[first - low:count], Q[first - 1:high - 1], first == 1, 2 * scale, operands)
            if low:
                slots[CHUNK:CHUNK + 2] = slots[0:2].clone()
        return slots[0].clone()
    finally:
        workspace.give(work)
        if kept is not None:
            workspace.give(kept)


def _advance(A, current, previous, out, center, scale, sign):
    """out = Q_{j+1} = 2 M Q_j + σ Q_{j−1} (Q_1 = M Q_0 when ``previous`` is None), M = (A − cI)·scale."""
    factor = scale if previous is None else 2 * scale
    if previous is None:
        mm_into(A, current, out)
        out.mul_(factor)
    else:
        torch.addmm(previous, A, current, beta=sign, alpha=factor, out=out)
    if center:
        out.add_(current, alpha=-center * factor)


def _add_pairs(adjoint, lam, right, halve_first, alpha, operands):
    """∂A += alpha·Σ_b w_b lam_b right_bᵀ over the blocks b of one chunk (w_b = 1; ½ for Q̄_1 if ``halve_first``)."""
    count, n, k = lam.shape
    left = operands[: count * n * k].view(n, count, k)
    left.copy_(lam.permute(1, 0, 2))
    if halve_first:
        left[:, 0].mul_(0.5)
    paired = operands[count * n * k: 2 * count * n * k].view(n, count, k)
    paired.copy_(right.permute(1, 0, 2))
    adjoint.add_product(left.view(n, count * k), paired.view(n, count * k), alpha)
