"""What a call of :func:`torchflow.expm.expm_multiply` did, returned with ``return_info=True``."""
from dataclasses import dataclass, field
from typing import List, Optional

import torch


@dataclass
class ExpmInfo:
    """Work and accuracy report of one ``expm_multiply`` call.

    Attributes
    ----------
    method : str
        Registry name of the method that ran.
    tol : float
        The relative tolerance that was targeted.
    matvecs : int
        Products with A; one product with all k columns of an (n, k) block counts once.
    accepted_steps, rejected_steps : int or None
        Time steps taken and step-size trials thrown away (Krylov rejections cost no
        products: a rejected step is retried on the same basis with a smaller step).
        None where the method does not expose them (adaptive torchdiffeq solvers).
    krylov_sizes : list of int
        Basis size of every accepted Krylov step (empty for other methods).
    error_estimate : float or None
        Largest estimated relative error over all output times and columns, in the sense
        documented by :func:`~torchflow.expm.expm_multiply`; None where the method has
        no estimate of its own (``"ode"``).
    error_estimates : (len(t),) tensor or None
        The same estimate per output time (largest over the columns).
    orthogonalization : str or None
        For ``"krylov"``: the Gram–Schmidt variant that produced the last step
        (``"incomplete"`` or ``"full"``; ``orth="auto"`` starts incomplete and may switch).
        With ``recurrence="lanczos"``, "incomplete" is the plain three-term recurrence and
        "full" the one reorthogonalised against the whole basis.
    exhausted : bool
        For ``"krylov"``: some step found an invariant subspace or spanned the whole space
        (n blocks, fully orthogonalised), which makes that step exact.
    recurrence : str or None
        For ``"krylov"``: ``"arnoldi"`` or ``"lanczos"`` (Hermitian or skew-Hermitian A,
        see ``structure`` of :func:`~torchflow.expm.expm_multiply`).
    structure : str or None
        For ``"krylov"``: the structure of A the recurrence used, ``"general"``,
        ``"hermitian"`` or ``"skew-hermitian"`` (given, or found by ``structure="auto"``).
    chosen : str or None
        Why ``method`` differs from the one asked for: ``method="krylov"`` on a small or
        stiff stored A runs ``"dense"`` (see ``small`` of
        :func:`~torchflow.expm.expm_multiply`), e.g. ``"dense: n = 7 <= 128"``.
    krylov_m_max : int or None
        For ``"krylov"``: the largest basis a step could use.
    krylov_m_max_reason : str or None
        Why that size: the ``m_max`` default or option, n (the whole space), or the
        memory budget (``max_memory``), with the figures.
    basis_in_output : bool
        For ``"krylov"``: a sweep was computed in one step whose basis was built in the rows
        of the output it then filled, with no buffer of its own (the first touch of one is a
        page fault per 4 KiB on the CPU); see ``krylov._output_rows_for_basis``.
    adjoint : str or None
        Set by the backward of a differentiable call: ``"chebyshev (degree d)"`` or
        ``"solver"`` (see ``adjoint`` of :func:`~torchflow.expm.expm_multiply`).
    """

    method: str
    tol: float
    matvecs: int = 0
    accepted_steps: Optional[int] = 0
    rejected_steps: Optional[int] = 0
    krylov_sizes: List[int] = field(default_factory=list)
    error_estimate: Optional[float] = None
    error_estimates: Optional[torch.Tensor] = None
    orthogonalization: Optional[str] = None
    exhausted: bool = False
    recurrence: Optional[str] = None
    structure: Optional[str] = None
    chosen: Optional[str] = None
    krylov_m_max: Optional[int] = None
    krylov_m_max_reason: Optional[str] = None
    basis_in_output: bool = False
    adjoint: Optional[str] = None
