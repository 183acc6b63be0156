r"""Whether A is Hermitian or skew-Hermitian, which lets ``"krylov"`` run the Lanczos recurrence.

``structure="auto"`` (the default of :func:`~torchflow.expm.expm_multiply`) decides once
per call, exactly (entry by entry, no tolerance: a matrix that is symmetric only up to
rounding is general, and may be declared with ``structure=``):

* sparse CSR A: first a sample of ``SAMPLES`` stored entries a_ij against a_ji (a few
  small gathers; a nonsymmetric A such as D_v is rejected here, for less than a
  product), then every entry against the transposed pattern (:mod:`.transpose`, kept
  for the same pattern between calls): A = Aᴴ or A = −Aᴴ. A pattern with unsorted
  column indices counts as general;
* dense A: A against ±Aᴴ (n² compares);
* a matrix-free A: general (declare the structure with ``structure=``).

A real skew-symmetric A is ``"skew-hermitian"`` only with complex B (its Lanczos
recurrence runs on iA, which is complex); with real B it runs the general recurrence.
"""
import torch

from . import workspace
from .transpose import TransposedPattern

STRUCTURES = ("auto", "general", "hermitian", "skew-hermitian")
# Stored entries compared with their transposed entries before the full check.
SAMPLES = 64


def resolve_structure(operator, structure):
    """The structure the Krylov recurrence uses: "general", "hermitian" or "skew-hermitian".

    Parameters
    ----------
    operator : Operator
        The validated A (its dtype is the solve's, after promotion).
    structure : {"auto", "general", "hermitian", "skew-hermitian"}
        An explicit structure is trusted (not checked: a wrong claim gives wrong results).

    Raises
    ------
    ValueError
        Unknown ``structure``, or "skew-hermitian" for real A and B.
    """
    if structure not in STRUCTURES:
        raise ValueError(f"structure must be one of {STRUCTURES}, got {structure!r}")
    if structure == "skew-hermitian" and not operator.dtype.is_complex:
        raise ValueError(
            "structure='skew-hermitian' needs complex A or B (the Lanczos recurrence runs on iA, which is "
            "complex); for real A and B use structure='general'"
        )
    if structure != "auto":
        return structure
    if operator.kind == "operator" or operator.n == 0:
        return "general"
    with torch.no_grad():
        for sign, name in ((1, "hermitian"), (-1, "skew-hermitian")):
            if name == "skew-hermitian" and not operator.dtype.is_complex:
                continue
            if _equals_signed_adjoint(operator, sign):
                return name
    return "general"


def _equals_signed_adjoint(operator, sign):
    """A == sign·Aᴴ exactly."""
    A = operator.A
    if operator.kind == "dense":
        adjoint = A.mH if A.is_complex() else A.T
        return bool(torch.equal(A, sign * adjoint))
    # detach(): a strided view of the values, which (unlike values() itself) has a real view.
    crow, col, values = A.crow_indices(), A.col_indices(), A.values().detach()
    if not _sample_matches(crow, col, values, sign):
        return False
    pattern = workspace.for_pattern(crow, col, lambda: TransposedPattern(crow, col, operator.n))
    if not (torch.equal(pattern.transposed_crow.to(crow.dtype), crow)
            and torch.equal(pattern.transposed_col.to(col.dtype), col)):
        return False
    # a_ij = sign·conj(a_ji) part by part on the real view: negate the transposed entries'
    # imaginary parts (Hermitian) or real parts (skew), in place, no complex multiply.
    if values.is_complex():
        values = torch.view_as_real(values)
        transposed = values.index_select(0, pattern.order)
        transposed[:, 0 if sign < 0 else 1].neg_()
    else:
        transposed = values.index_select(0, pattern.order)
        if sign < 0:
            transposed.neg_()
    return bool(torch.equal(values, transposed))


def _sample_matches(crow, col, values, sign):
    """For ``SAMPLES`` evenly spaced stored entries a_ij: a_ji (0 if not stored) == sign·conj(a_ij)."""
    nnz = len(values)
    if nnz == 0:
        return True
    picks = torch.linspace(0, nnz - 1, min(nnz, SAMPLES), device=values.device).round().long()
    rows = torch.searchsorted(crow.long(), picks, right=True) - 1
    cols = col[picks].long()
    starts, stops = crow[cols].long(), crow[cols + 1].long()
    width = int((stops - starts).max())
    if width == 0:
        found = torch.zeros_like(values[picks])
    else:
        slots = starts[:, None] + torch.arange(width, device=values.device)
        inside = slots < stops[:, None]
        slots = torch.where(inside, slots, 0)
        hits = inside & (col[slots].long() == rows[:, None])
        found = torch.where(hits, values[slots], torch.zeros_like(values[slots])).sum(1)
    expected = sign * (values[picks].conj() if values.is_complex() else values[picks])
    return bool(torch.equal(found, expected))
