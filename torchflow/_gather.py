"""Row-wise helpers for the million-row arrays of mesh operators: gathers, dot products."""
import torch


def gather_rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[index]`` for an integer ``index`` of any shape: (*index.shape, *values.shape[1:]).

    Written with ``index_select`` on the flattened index, which on the CPU is several times
    faster than advanced indexing for the million-entry gathers of mesh operators (face corners,
    edge ends), and differentiable in ``values`` all the same.
    """
    return values.index_select(0, index.reshape(-1)).view(*index.shape, *values.shape[1:])


def dot_rows(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(…, N): the dot products of the rows of two (…, N, 3) tensors (broadcast), ``(a * b).sum(-1)``.

    By columns: on the CPU a sum over a size-3 last axis is several times slower than two
    fused multiply-adds of columns. Differentiable.
    """
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.addcmul(torch.addcmul(a0 * b0, a1, b1), a2, b2)
