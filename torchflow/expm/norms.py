"""Column norms of (n, k) blocks that neither underflow nor overflow, real or complex.

torch's (and numpy's) vector norms sum the squares as they are: entries of 1e-170 have
norm 0 and entries of 1e160 norm inf in float64, which a solver reads as a zero column
or a lost cause. The solve is linear in B, so such a B must give scale × the answer of
the unscaled one: where a norm comes out 0 or inf, it is recomputed from the column
divided by its largest entry.
"""
import math

import torch


def _real(X):
    """The real view of X (its real and imaginary parts as a last axis of 2), or X if real."""
    return torch.view_as_real(X) if X.is_complex() else X


def column_norms(X):
    """‖X_c‖ (k,) float64 of the columns of an (n, k) block.

    Through the real view for complex X: torch's complex norm kernel is about 20× slower
    on the CPU (n = 65536: 1.7 ms against 0.07 ms).
    """
    real, axes = (torch.view_as_real(X), (0, 2)) if X.is_complex() else (X, 0)
    norms = torch.linalg.vector_norm(real, dim=axes).to(torch.float64)
    if bool(((norms == 0) | (norms == math.inf)).any()):
        # A zero column, or squares that under- or overflowed (torch's norms do not
        # rescale, so 1e-170 entries have norm 0): each column by its largest entry.
        largest = real.abs().amax(dim=axes)
        largest = torch.where(largest > 0, largest, torch.ones_like(largest))
        shape = (1, -1, 1) if X.is_complex() else (1, -1)
        norms = torch.linalg.vector_norm(real / largest.view(shape), dim=axes).to(torch.float64) * largest
    return norms
