"""Vertex ids given by a user: integers of any integer type, or a boolean mask of the vertices.

One reading for every entry point that takes vertices (geodesic sources, trace seeds), so
that nothing is reinterpreted: a boolean mask of |V| entries selects the vertices where it is
True; integers of any integer type (Python, numpy, torch) are ids; anything else (floats,
which would be truncated, a mask of another length, text, None) is refused.
"""
import numbers

import numpy as np
import torch


def as_vertex_ids(value, n_vertices, *, name="vertex ids", device=None):
    """``value`` as a 1-D ``torch.long`` tensor of vertex ids (range not checked).

    Parameters
    ----------
    value : int, sequence of int, integer array or tensor (any shape up to 1-D), or (|V|,) bool mask
    n_vertices : int
        |V|, the length a boolean mask must have.
    name : str
        What the ids are, for the error messages ("sources", "vertex seeds").
    device : torch.device, optional

    Returns
    -------
    (K,) long tensor

    Raises
    ------
    TypeError
        None, text, floats, complex numbers, a bare bool, or anything not made of integers.
    ValueError
        A boolean mask whose length is not |V|, or ids of more than one dimension.
    """
    if value is None or isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be vertex ids (integers) or a boolean mask of the {n_vertices} vertices, "
                        f"got {type(value).__name__}")
    if isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be vertex ids or a boolean mask of the {n_vertices} vertices, "
                        f"got the single bool {value}")
    if isinstance(value, numbers.Integral):
        value = [int(value)]
    try:
        ids = torch.as_tensor(value, device=device)
    except (TypeError, ValueError, RuntimeError) as error:
        raise TypeError(f"{name} must be vertex ids (integers) or a boolean mask of the {n_vertices} vertices, "
                        f"got {type(value).__name__} ({error})") from None
    if ids.layout != torch.strided:
        raise TypeError(f"{name} must be a dense tensor of vertex ids, got layout {ids.layout} (use .to_dense())")
    if ids.numel() == 0 and ids.dtype.is_floating_point:
        return ids.reshape(-1).long()  # an empty list: no ids, not floats
    if ids.dtype == torch.bool:
        if ids.shape != (n_vertices,):
            raise ValueError(f"a boolean mask of {name} must have one entry per vertex, shape ({n_vertices},), "
                             f"got {tuple(ids.shape)}")
        return ids.nonzero().flatten()
    if ids.dtype.is_floating_point or ids.is_complex():
        raise TypeError(f"{name} must be an integer tensor of vertex ids, got {ids.dtype} (a fractional id would be "
                        "truncated); "
                        "convert with .long() if the values are whole")
    if ids.ndim > 1:
        raise ValueError(f"{name} must be a 1-D tensor of vertex ids, got shape {tuple(ids.shape)}")
    return ids.reshape(-1).long()
