"""The record of a Krylov forward's steps, which the adjoint reads (see :mod:`.krylov_gradient`).

On every accepted step [start, start + length] the forward's value is
X(start + s) = Σ_i c_i(s) V_i with c(s) = β exp(s H) e_1 on that step's basis V.
"""
import bisect
from dataclasses import dataclass
from typing import Optional

import torch

from . import workspace
from .matrix_exponential import matrix_exp_column


@dataclass
class Step:
    """One accepted step: |t| ∈ [start, start + length], basis of ``size`` blocks from X."""

    start: float
    length: float
    size: int
    beta: torch.Tensor
    X: torch.Tensor
    weights: Optional[torch.Tensor]
    window: Optional[int]
    H: torch.Tensor

    def coefficients(self, sign, offset):
        """β exp(sign·offset·H) e_1 (size,) float64: X(start + offset) = Σ_i c_i V_i."""
        return matrix_exp_column(sign * offset * self.H) * self.beta


class Trajectory:
    """The forward's Krylov steps, kept under autograd: X(s) = Σ_i c_i(s) V_i on every step.

    The solver's observer: it records every accepted step (start, length, H, β and its
    start block, n × k) and keeps each sweep's last basis in place. The adjoint reads the
    coefficient recurrences off the records and the bases off :meth:`basis`; a step whose
    basis is not in place is rebuilt from its start block (its products again, one step at
    a time), so memory is one basis per sweep plus the start blocks, whatever the number
    of steps. :meth:`release` hands the bases back to the workspace pool; a later read
    rebuilds them (a second backward through a retained graph).
    """

    def __init__(self):
        self.steps = {}
        self.arnoldis = {}
        self.holding = {}

    def step(self, sign, arnoldi, start, length, beta, X, window):
        """Record an accepted step of the sweep of this sign (the solver's observer hook)."""
        m = arnoldi.size
        record = Step(start, length, m, beta, X.clone(), arnoldi.start_weights, window, arnoldi.H[:m, :m].clone())
        self.steps.setdefault(sign, []).append(record)

    def keeps(self, sign, arnoldi):
        """Hold the sweep's basis, which holds its last step."""
        self.arnoldis[sign] = arnoldi
        self.holding[sign] = len(self.steps[sign]) - 1
        return True

    def pieces(self, sign, low, high):
        """[(step number, a, b)]: [low, high] split at the step boundaries, highest first."""
        steps = self.steps[sign]
        starts = [step.start for step in steps]
        first = max(0, bisect.bisect_right(starts, low) - 1)
        last = max(0, bisect.bisect_left(starts, high) - 1)
        return [(number, max(low, steps[number].start), high if number == last else min(high, steps[number + 1].start))
                for number in range(last, first - 1, -1)]

    def basis(self, sign, number):
        """(step, its basis blocks (size, n, k)), rebuilding the basis if another step holds the buffer."""
        step = self.steps[sign][number]
        arnoldi = self.arnoldis[sign]
        if self.holding.get(sign) != number:
            if arnoldi.buffer is None:
                arnoldi = self.arnoldis[sign] = self._new_arnoldi(arnoldi)
            arnoldi.start(step.X, step.weights)
            for _ in range(step.size):
                arnoldi.extend(step.window)
            self.holding[sign] = number
        return step, arnoldi.V[: step.size]

    @staticmethod
    def _new_arnoldi(released):
        """A fresh buffer for a released recurrence (Arnoldi or Lanczos), same operator and sizes."""
        buffer = workspace.take((released.m_max + 1) * released.n * released.k, released.dtype, released.operator.device)
        return released.like(buffer)

    def release(self):
        """Give the bases back to the workspace pool (they are rebuilt if read again)."""
        for arnoldi in self.arnoldis.values():
            if arnoldi.buffer is not None:
                workspace.give(arnoldi.buffer)
                arnoldi.buffer = arnoldi.V = None
        self.holding.clear()
