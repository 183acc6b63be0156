"""Aᵀ for the adjoint: the transposed CSR pattern, and Aᵀ of a matrix-free operator.

For a CSR A (n × n, nnz entries) the pattern of Aᵀ is one stable sort of the nnz keys
col·n + row; ``order`` carries A's values onto it, so Aᵀ for new values on the same
pattern is one gather. For complex A the adjoint needs Aᴴ: the values are conjugated.
"""
import torch

from ..sparse import csr_rows, unchecked_csr
from . import workspace


class TransposedOperator:
    """Aᵀ of a matrix-free operator as the vector–Jacobian product of its ``matmul``."""

    def __init__(self, operator):
        self.operator = operator
        self.shape = (operator.n, operator.n)

    def matmul(self, X):
        with torch.enable_grad():
            Z = torch.zeros_like(X, requires_grad=True)
            product = self.operator.matmul(Z)
            if not product.requires_grad:
                raise TypeError(
                    "the gradient with respect to B for a matrix-free A needs Aᵀ, taken as the "
                    "vector-Jacobian product of A.matmul: implement matmul with differentiable torch operations"
                )
            return torch.autograd.grad(product, Z, X)[0]


class TransposedPattern:
    """The CSR pattern of Aᵀ (``transposed_crow``, ``transposed_col``) and the permutation
    ``order`` that carries A's nnz values onto it."""

    def __init__(self, crow, col, n):
        rows = csr_rows(crow)
        self.order = torch.argsort(col.long() * n + rows, stable=True)
        self.transposed_col = rows[self.order]
        counts = torch.bincount(col.long(), minlength=n)
        self.transposed_crow = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])


def transposed_csr(A):
    """Aᴴ (Aᵀ for real A) of a CSR matrix as CSR with sorted indices (values copied once)."""
    crow, col = A.crow_indices(), A.col_indices()
    pattern = workspace.for_pattern(crow, col, lambda: TransposedPattern(crow, col, A.shape[0]))
    values = A.values()[pattern.order]
    return unchecked_csr(
        pattern.transposed_crow, pattern.transposed_col, values.conj_physical() if values.is_complex() else values,
        A.shape,
    )
