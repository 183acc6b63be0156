"""Column norms of (n, k) blocks that neither underflow nor overflow, real or complex.

torch's (and numpy's) vector norms sum the squares as they are: entries of 1e-170 have
norm 0 and entries of 1e160 norm inf in float64, which a solver reads as a zero column
or a lost cause. The solve is linear in B, so such a B must give scale × the answer of
the unscaled one: where a norm comes out 0 or inf, it is recomputed from the column
divided by its largest entry.
"""
import math

import torch


def real_view(X):
    """The real view of X (its real and imaginary parts as a last axis of 2), or X if real."""
    return torch.view_as_real(X) if X.is_complex() else X


def column_norms(X, rescale=True):
    """‖X_c‖ (k,) float64 of the columns of an (n, k) block.

    Through the real view for complex X: torch's complex norm kernel is about 20× slower
    on the CPU (n = 65536: 1.7 ms against 0.07 ms). ``rescale=False`` skips the check for
    norms that left the float range, and its host sync: for the many small blocks of a
    loop whose start block passed it (:func:`in_float_range`).
    """
    real, axes = (torch.view_as_real(X), (0, 2)) if X.is_complex() else (X, 0)
    norms = torch.linalg.vector_norm(real, dim=axes).to(torch.float64)
    if rescale and bool(((norms == 0) | (norms == math.inf)).any()):
        # A zero column, or squares that under- or overflowed (torch's norms do not
        # rescale, so 1e-170 entries have norm 0): each column by its largest entry.
        largest = real.abs().amax(dim=axes)
        largest = torch.where(largest > 0, largest, torch.ones_like(largest))
        shape = (1, -1, 1) if X.is_complex() else (1, -1)
        norms = torch.linalg.vector_norm(real / largest.view(shape), dim=axes).to(torch.float64) * largest
    return norms


def in_float_range(X):
    """Whether the plain (unrescaled) column norms of X are all right: each positive and
    finite, or zero for a zero column."""
    real, axes = (torch.view_as_real(X), (0, 2)) if X.is_complex() else (X, 0)
    norms = torch.linalg.vector_norm(real, dim=axes)
    return bool((torch.isfinite(norms) & ((norms > 0) | (real == 0).all(dim=axes))).all())
