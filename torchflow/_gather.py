"""Row gathers by an index tensor of any shape."""
import torch


def gather_rows(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[index]`` for an integer ``index`` of any shape: (*index.shape, *values.shape[1:]).

    Written with ``index_select`` on the flattened index, which on the CPU is several times
    faster than advanced indexing for the million-entry gathers of mesh operators (face corners,
    edge ends), and differentiable in ``values`` all the same.
    """
    return values.index_select(0, index.reshape(-1)).view(*index.shape, *values.shape[1:])
