r"""∂A exactly on the Krylov steps of the forward and of the adjoint (no quadrature).

On a piece [a, b] inside one forward step (basis V, y(σ) = Σ_i c_i(σ) V_i, recorded by
:class:`~.trajectory.Trajectory`) and one λ step (basis W, λ(σ) = Σ_l d_l(σ) W_l) the
coefficient vectors follow c(σ) = exp(s(σ − a)H) c(a) and d(σ) = exp(s(b − σ)H_λ) d(b), so

    M = ∫_a^b d(σ) c(σ)ᵀ dσ = top-right block of exp((b − a) [[s H_λ, d(b) c(a)ᵀ], [0, s Hᵀ]])

(Van Loan), and ∂A += s Σ_i (Σ_l M_li W_l) V_iᵀ: one small exponential per piece, one
GEMM per λ basis and one sampled product per forward step.
"""
import math

import torch

from . import workspace
from .matrix_exponential import matrix_exp, matrix_exp_column

# Basis blocks per sampled product when a forward step's ∂A is formed.
FLUSH_BLOCKS = 24
# Van Loan's corner (b − a)·d(b) c(a)ᵀ is scaled down to the size of the diagonal blocks
# once it exceeds them by this factor (see KrylovIntegral.add_lambda_step).
_CORNER_RATIO = 2.0**16


class KrylovIntegral:
    """s ∫ λ(σ) y(σ)ᵀ dσ of one sweep, exactly on the Krylov steps of y and λ (module docstring).

    Λ_i += Σ_l M_li W_l is added while the λ basis W is in place (:class:`LambdaSteps`,
    :class:`StepAccumulator`); once the walk is below a forward step, ∂A += s Σ_i Λ_i V_iᵀ
    on the pattern, one sampled product per ``FLUSH_BLOCKS`` blocks. Memory: one Λ (the
    size of a forward basis), ``StepAccumulator.ROWS`` waiting blocks per overlapped
    forward step, and the transposed blocks.
    """

    def __init__(self, adjoint, trajectory, sign, tol):
        self.adjoint = adjoint
        self.trajectory = trajectory
        self.sign = sign
        self.drop = 1e-2 * tol
        self.accumulated = {}

    def add_lambda_step(self, anchor, start, length, beta, H, W):
        """Integrate the λ step u ∈ [start, start + length] (σ = anchor − u), basis W (m, n, k)."""
        sign = self.sign
        low, high = anchor - start - length, anchor - start
        for number, a, b in self.trajectory.pieces(sign, low, high):
            forward = self.trajectory.steps[sign][number]
            c = forward.coefficients(sign, a - forward.start)
            d = matrix_exp_column(sign * (anchor - b - start) * H) * beta
            size, lam_size = len(c), len(d)
            corner = torch.outer(d, c.conj())
            factor = _corner_factor(b - a, corner, H, forward.H)
            block = c.new_zeros((lam_size + size, lam_size + size))
            block[:lam_size, :lam_size] = sign * H
            block[:lam_size, lam_size:] = corner if factor == 1.0 else corner / factor
            block[lam_size:, lam_size:] = sign * forward.H.mH
            integral = matrix_exp((b - a) * block)[:lam_size, lam_size:]
            if factor != 1.0:
                integral = integral * factor
            if number not in self.accumulated:
                self.accumulated[number] = StepAccumulator(W, size)
            self.accumulated[number].add(W, integral, self.drop)

    def passed(self, low):
        """The walk is below σ = ``low``: finish the forward steps above it.

        Called after a λ solve has returned its basis to the pool, which the transpose
        of V then reuses.
        """
        self._flush(lambda step: step.start >= low)

    def _flush(self, done):
        """∂A += s Σ_i Λ_i V_iᵀ for the forward steps that are ``done``."""
        steps = self.trajectory.steps[self.sign]
        for number in sorted(self.accumulated, reverse=True):
            if not done(steps[number]):
                continue
            _, V = self.trajectory.basis(self.sign, number)
            size, n, k = V.shape
            accumulator = self.accumulated.pop(number)
            accumulated = accumulator.value().mul_(self.sign)
            # V and Λ go into the sampled product FLUSH_BLOCKS blocks at a time, so the
            # transposed copies stay small.
            scratch = workspace.take(2 * min(size, FLUSH_BLOCKS) * n * k, V.dtype, V.device)
            for first in range(0, size, FLUSH_BLOCKS):
                count = min(FLUSH_BLOCKS, size - first)
                left = scratch[: count * n * k].view(n * k, count).copy_(accumulated[:, first:first + count])
                right = scratch[count * n * k: 2 * count * n * k].view(n * k, count)
                right.copy_(V[first:first + count].reshape(count, n * k).T)
                self.adjoint.add_product(left.view(n, k * count), right.view(n, k * count))
            accumulator.release()
            workspace.give(scratch)

    def finish(self):
        self._flush(lambda step: True)


def _corner_factor(length, corner, H, forward_H):
    """The power of two by which Van Loan's corner is divided before the exponential (1.0: none).

    M is linear in the corner, so M(E) = γ M(E/γ) exactly for γ a power of two. The
    exponential's scaling comes from the block's norm: a corner (b − a)|d cᵀ| far above
    the diagonal blocks (b − a)‖H‖ (‖A‖ = 1e-200 at t = 1e200: a corner of 1e200 beside
    blocks of order 1) scales them below ε of the identity, and the squarings then lose
    them. Scaled to their size, the corner costs no squarings of its own.
    """
    size = length * float(corner.abs().max())
    if not size > _CORNER_RATIO:
        return 1.0
    diagonal = max(1.0, length * float(H.abs().sum(0).max()), length * float(forward_H.abs().sum(0).max()))
    if not size > _CORNER_RATIO * diagonal:
        return 1.0
    return math.ldexp(1.0, min(math.frexp(size / diagonal)[1], 1023))


class StepAccumulator:
    """Λ = Σ Wᵀ M of one forward step, (n·k, m): the layout of the sampled product's operand.

    Each piece's M (m_λ × m) is cut to its significant columns (early in the forward
    step y needs only its leading blocks: c_i(σ) decays like (σ‖A‖)^i / i!) and to its
    numerical rank ρ (an SVD, singular values below ``drop`` of the largest left out),
    and its rows (U S)ᵀ W wait in a buffer of ``ROWS`` blocks: one GEMM then adds many
    pieces to Λ, instead of one pass over Λ per piece.
    """

    ROWS = 32

    def __init__(self, like, size):
        self.blocks = like[0].numel()
        self.size = size
        self.dtype, self.device = like.dtype, like.device
        self.buffer = workspace.take(self.blocks * size, self.dtype, self.device)
        self.accumulated = self.buffer[: self.blocks * size].view(self.blocks, size).zero_()
        self.rows_buffer = None
        self.factors = []
        self.count = 0

    def add(self, W, integral, drop):
        """Λ += Wᵀ M for a λ basis W (m_λ, n, k) and M = ``integral`` (m_λ × m, float64)."""
        magnitude = integral.abs().amax(0)
        if not bool(magnitude.max() > 0):
            return
        used = int((magnitude > drop * magnitude.max()).nonzero().max()) + 1
        U, S, Vh = torch.linalg.svd(integral[:, :used], full_matrices=False)
        rank = int((S > drop * S[0]).sum())
        flat = W.reshape(len(W), -1)
        if rank > self.ROWS:
            self.accumulated[:, :used].addmm_(flat.T, integral[:, :used].to(self.dtype))
            return
        if self.count + rank > self.ROWS:
            self._settle()
        if self.rows_buffer is None:
            self.rows_buffer = workspace.take(self.ROWS * self.blocks, self.dtype, self.device)
        rows = self.rows_buffer[: self.ROWS * self.blocks].view(self.ROWS, self.blocks)
        torch.mm((U[:, :rank] * S[:rank]).T.to(self.dtype), flat, out=rows[self.count:self.count + rank])
        factor = integral.new_zeros((rank, self.size))
        factor[:, :used] = Vh[:rank]
        self.factors.append(factor)
        self.count += rank

    def _settle(self):
        if self.count:
            rows = self.rows_buffer[: self.ROWS * self.blocks].view(self.ROWS, self.blocks)[: self.count]
            self.accumulated.addmm_(rows.T, torch.cat(self.factors).to(self.dtype))
        self.factors, self.count = [], 0

    def value(self):
        """Λ with every waiting piece added."""
        self._settle()
        return self.accumulated

    def release(self):
        workspace.give(self.buffer)
        if self.rows_buffer is not None:
            workspace.give(self.rows_buffer)


class LambdaSteps:
    """The observer of a λ solve: hands every accepted step to the integral, keeps nothing."""

    def __init__(self, integral, anchor):
        self.integral = integral
        self.anchor = anchor

    def step(self, sign, arnoldi, start, length, beta, X, window):
        m = arnoldi.size
        self.integral.add_lambda_step(self.anchor, start, length, beta, arnoldi.H[:m, :m], arnoldi.V[:m])

    def keeps(self, sign, arnoldi):
        return False
