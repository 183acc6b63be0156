"""What the backward holds of A: A and Aᵀ (Aᴴ for complex A), the rate bound ρ and ∂A.

∂A is accumulated as Σ alpha · left · rightᴴ over (n, K) blocks: on A's pattern for a
CSR A (nnz values, by sampled products; never an n × n matrix), dense for a dense A,
and not at all for a matrix-free A (gradients reach B and t only).
"""
import functools

import torch

from .linear_operator import Operator
from .transpose import TransposedOperator, transposed_csr


def trusted_operator(matrix, like):
    """``matrix`` as an :class:`Operator` with the dtype and device of the validated ``like``."""
    operator = Operator(matrix)
    operator.dtype, operator.device = like.dtype, like.device
    return operator




class AdjointOperator:
    """A (detached), Aᵀ, the rate bound ρ and the accumulated ∂A.

    Parameters
    ----------
    operator : Operator
        The forward's A.
    with_matrix : bool
        Accumulate ∂A (stored A only).
    """

    def __init__(self, operator, with_matrix):
        self.matrix = operator.A.detach() if isinstance(operator.A, torch.Tensor) else operator.A
        self.operator = trusted_operator(self.matrix, operator)
        self.kind = operator.kind
        self.with_matrix = with_matrix
        if self.kind == "sparse":
            self.transposed = transposed_csr(self.matrix)
        elif self.kind == "dense":
            self.transposed = self.matrix.mH.resolve_conj().contiguous()
        else:
            self.transposed = TransposedOperator(operator)
        self.transposed_operator = trusted_operator(self.transposed, operator)
        if with_matrix:
            self.grad = torch.zeros_like(self.matrix.values() if self.kind == "sparse" else self.matrix)

    @functools.cached_property
    def rate(self):
        """ρ = max(‖Ã‖₁, ‖Ãᵀ‖₁), Ã = A − μI with the shift μ = tr(A) / n that cancels in λ yᵀ."""
        n = self.operator.n
        if not n:
            return 0.0
        shift = self.operator.trace().item() / n  # complex for a complex A
        return max(float(Operator(M).shifted_norm1(shift)) for M in (self.matrix, self.transposed))

    def add_product(self, left, right, alpha=1.0):
        """∂A += alpha · left · rightᴴ (on the pattern for a sparse A); left, right: (n, K)."""
        if self.kind == "sparse":
            # A sampled dense-dense product: only the stored entries are formed.
            self.grad += torch.sparse.sampled_addmm(self.matrix, left, right.mH, beta=0.0, alpha=alpha).values()
        else:
            self.grad.addmm_(left, right.mH, alpha=alpha)
