r"""exp(tA) · B on a time grid: ``expm_multiply`` and its method registry.

    X(t_i) = exp(t_i A) B,   i.e. the solution of dX/dt = A X, X(0) = B, at every t_i,

for sparse (CSR/COO), dense or matrix-free A of size n × n and B of shape (n,) or (n, k),
real or complex (float32/64, complex64/128), B dense or torch sparse (made dense once).

``METHODS`` maps names to :class:`~.method.Method` objects, like torchdiffeq's ``SOLVERS``
(the protocol a method follows is in :mod:`.method`):

* ``"krylov"`` (default): adaptive Arnoldi steps with dense output (:mod:`.krylov`);
* ``"taylor"``: truncated Taylor series after Al-Mohy & Higham (:mod:`.taylor`);
* ``"ode"``: torchdiffeq ``odeint`` on dX/dt = A X, the independent cross-check (:mod:`.ode`);
* ``"dense"``: dense matrix exponentials (:mod:`.matrix_exponential`), small n only (:mod:`.dense`).

Gradients reach A's values (CSR: on its pattern), a dense A, B and a tensor t through a
``torch.autograd.Function`` (:mod:`.function`) whose backward is an adjoint:

* ∂B = Σ_i exp(t_i Aᵀ) G_i;  ∂t_i = ⟨G_i, A X(t_i)⟩;
* ∂A = Σ_i ∫_0^{t_i} exp((t_i − s)Aᵀ) G_i X(s)ᵀ ds.

How each is computed, and what it costs, is in docs/EXPM.md.
"""
import functools
import math
import warnings

import torch

from .._eager import eager_under_compile
from .._stack import outside_stacklevel

from .dense import MAX_DENSE_SIZE, expm_multiply_dense, preferred
from .function import ADJOINTS, differentiable_solve, requires_grad
from .info import ExpmInfo
from .krylov import expm_multiply_krylov
from .memory import SolveMemoryError, check_solve_memory
from .method import Method
from .ode import expm_multiply_ode
from .problem import TOLERANCE_FLOOR_EPS, default_tol, make_problem, refuse_transforms, tolerance_floor
from .structure import STRUCTURES, resolve_structure
from .taylor import expm_multiply_taylor
from .trajectory import Trajectory
from .workspace import release_workspace

METHODS = {
    method.name: method
    for method in (
        Method("krylov", expm_multiply_krylov, trajectory=Trajectory),
        Method("taylor", expm_multiply_taylor),
        Method("ode", expm_multiply_ode),
        Method("dense", expm_multiply_dense),
    )
}


# A graph break for torch.compile (adaptive, data-dependent steps): run eagerly inside compiled code.
@eager_under_compile
def expm_multiply(
    A, B, t, *, method="krylov", tol=None, adjoint="auto", structure="auto", return_info=False, out=None, **options
):
    r"""X(t_i) = exp(t_i A) B for a time or a grid of times.

    Parameters
    ----------
    A : (n, n) torch sparse CSR or COO tensor, dense tensor, or linear operator
        A matrix-free operator is any object with ``.shape`` and ``matmul(X)`` (or ``@``)
        accepting (n, k) tensors; COO is converted to CSR once.
    B : (n,) or (n, k) tensor, dense or torch sparse
        Same device as A; float32, float64, complex64 or complex128, the same as A's or
        real against complex (the real one is promoted to the pair's complex dtype, as in
        scipy: float64 with complex64 gives complex128); a sparse B is made dense once
        (the result is dense). The k columns are advanced
        together: one product with A per step serves all of them (``"krylov"`` builds
        one basis shared by the k columns; it keeps that buffer for the next call,
        see :func:`release_workspace`).
    t : float or 1-D sequence/tensor of times
        Any strictly monotone grid, increasing or decreasing, negative times allowed,
        not necessarily containing 0. Real: a tensor must have the real dtype of A and B
        (float64 for complex128) and their device. The grid
        is walked outward from t = 0 (positive times ascending, negative times
        descending), so no time is passed twice.
    method : {"krylov", "taylor", "ode", "dense"}
        See :data:`METHODS`.
    adjoint : {"auto", "chebyshev", "solver"}
        The backward pass when the call is differentiated (see Gradients in the module
        docs). ``"chebyshev"`` needs a stored A (sparse or dense tensor); its backward
        raises a RuntimeError when no degree up to ``chebyshev.SERIES_MAX`` meets tol on
        A's field-of-values box (``"auto"`` then takes the solver's adjoint).
    structure : {"auto", "general", "hermitian", "skew-hermitian"}
        For ``"krylov"``: whether A = Aᴴ ("hermitian", e.g. real symmetric: diffusion) or
        A = −Aᴴ ("skew-hermitian", e.g. A = −iH with H Hermitian: Schrödinger; complex A
        or B), which runs the Lanczos recurrence (:mod:`.lanczos`) instead of Arnoldi's:
        no Gram–Schmidt against the basis, one eigendecomposition of a real tridiagonal
        matrix for every step size and output time. ``"auto"`` (default) checks a stored A
        once, exactly (:mod:`.structure`: a sample of entries, then all of them against
        the transposed pattern; a nonsymmetric A costs less than a product); a
        matrix-free A is general unless declared. A declared structure is trusted, not
        checked. ``info.recurrence`` and ``info.structure`` say what ran. Other methods
        ignore it.
    tol : float, optional
        Relative accuracy target of every output, per column c (complex: Hermitian norms):

            ‖X̃_c(t_i) − X_c(t_i)‖₂ ≤ tol · max_s ‖X_c(s)‖₂,

        the maximum over s between 0 and t_i (for norm-preserving or contractive A this
        is ‖B_c‖; it is sampled at the steps and outputs). Default 1e-8 for float64 and
        complex128, 1e-5 for float32 and complex64 (reached on the complex cases of
        tests/test_expm_complex.py: complex128 ≤ 2.3e-9 and complex64 ≤ 2.5e-6 in the
        largest entry, every method; a skew-Hermitian A keeps ‖X(t)‖ to 1e-13 and 3.7e-7).
        The bound is exact for ``"krylov"`` and ``"taylor"`` up to the growth factor
        max ‖exp(sA)‖ that propagates earlier errors (≤ 1 for contractive or skew A;
        larger for strongly non-normal A with a hump, where the error may exceed tol by
        that factor). ``"ode"`` maps tol to rtol = tol/100 and
        atol = rtol·max|B| for its local error control. A tol below
        :func:`tolerance_floor` (64ε: 7.6e-6 for float32 and complex64, 1.4e-14 for
        float64 and complex128), which rounding alone exceeds, is raised to it with an
        :class:`ExpmToleranceWarning`.
    return_info : bool
        Also return an :class:`ExpmInfo` with the work done and the error estimate.
    out : tensor, optional
        Where to write the result: a contiguous tensor of the result's shape on B's
        device, of B's dtype or narrower (float32 samples of a float64 solve: the solve
        runs in float64 and each sample is rounded once, as it is written). Returned
        (viewed to the result's shape). Not with inputs that require grad.
    **options
        Passed to the method: ``"krylov"``: ``m_max``, ``max_memory``, ``orth`` ("auto" |
        "full" | "incomplete"), ``orth_window``, ``check_every``, and ``small`` ("auto" |
        "krylov"): with "auto" (default) and no other option, a stored A with n ≤ 128 and
        len(t)·n³ ≤ 2·10⁶, or n ≤ 1024, max|t|·‖A‖₁ ≥ n and len(t) ≤ 4, runs the
        ``"dense"`` method instead where its rounding ε·max|t|·‖A‖₁ is below tol / 10
        (faster there; ``info.method`` and ``info.chosen`` say so); ``"taylor"``: ``max_degree``;
        ``"ode"``: ``ode_method`` (default "dopri5"), ``rtol``, ``atol``, ``ode_options``;
        ``"dense"``: ``max_size``.

    Returns
    -------
    X : tensor
        (len(t), n, k) for a 1-D t and 2-D B, (len(t), n) for a 1-D t and 1-D B,
        (n, k) / (n,) for a scalar t. A B with no entries (k = 0, or n = 0 with a 0 × 0 A)
        has the empty result of that shape, with no products.
    info : ExpmInfo
        Only with ``return_info=True``. For ``"krylov"`` the reported
        ``error_estimate`` bounded the measured error on every case of the test suite
        (tests/test_expm.py); for strongly non-normal A it may be short by the factor
        max ‖exp(sA)‖ above.

    Raises
    ------
    SolveMemoryError
        (a MemoryError) The output and the method's working blocks would not fit in the
        memory available (:func:`torchflow.expm.memory.check_solve_memory`); nothing was
        allocated.
    ValueError
        Unknown method, adjoint or structure; ``structure="skew-hermitian"`` with real A and B; ``adjoint="chebyshev"`` with a matrix-free A;
        non-square A; B not (n,) / (n, k); t not scalar/1-D or not strictly monotone;
        NaN or inf in A, B or t; devices differ; A, B or out a meta tensor; out sharing
        memory with B or with a stored A; a matrix-free A whose first product is not of its
        operand's shape, dtype and device; n too large for ``"dense"``; ‖tA‖ beyond what
        ``"taylor"`` (a million substeps) or ``"dense"`` (scaling by 2^1000) can take.
    TypeError
        Unsupported type of A or B; integer or other unsupported dtypes; dtypes differ.
    RuntimeError
        ``method="ode"`` only: torchdiffeq's step size underflowed, or the integration took
        more than ``torchflow.expm.ode.MAX_EVALUATIONS`` products (a stiff flow); the message
        names the cause; ``"krylov"`` solves such problems.

    Warns
    -----
    ExpmToleranceWarning
        tol was below :func:`tolerance_floor` and was raised to it.
    ExpmOverflowWarning
        The result has NaN or inf entries.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {sorted(METHODS)}")
    if adjoint not in ADJOINTS:
        raise ValueError(f"unknown adjoint {adjoint!r}; choose one of {ADJOINTS}")
    if structure not in STRUCTURES:
        raise ValueError(f"unknown structure {structure!r}; choose one of {STRUCTURES}")
    refuse_transforms(A, B, t)
    problem = make_problem(A, B, t, out)
    # A given out= is allocated already; only the basis is new.
    check_solve_memory(problem.operator.n, problem.B.shape[1], 0 if out is not None else len(problem.times),
                       problem.dtype, problem.B.device, method=method, options=options)
    if adjoint == "chebyshev" and problem.operator.kind == "operator":
        raise ValueError(
            "adjoint='chebyshev' needs the entries of A (a sparse or dense tensor) to bound its field "
            "of values; a matrix-free operator takes adjoint='solver' (or 'auto')"
        )
    tolerance = default_tol(problem.dtype, tol)
    if tol is not None and float(tol) < tolerance:
        warnings.warn(
            f"expm_multiply ({method}, {str(problem.dtype).replace('torch.', '')}): tol={float(tol):g} is below what "
            f"this dtype can reach; solving at its floor {tolerance:.3g} ({TOLERANCE_FLOOR_EPS}·eps, "
            "torchflow.expm.tolerance_floor) instead",
            ExpmToleranceWarning,
            stacklevel=outside_stacklevel(),
        )
    if problem.dtype.is_complex and adjoint == "chebyshev":
        raise ValueError("adjoint='chebyshev' supports real A and B only; use adjoint='solver' (or 'auto')")
    chosen_method, chosen = METHODS[method], None
    empty = not problem.B.numel()
    if method == "krylov":
        small = options.pop("small", "auto")
        if small not in ("auto", "krylov"):
            raise ValueError(f"small must be 'auto' or 'krylov', got {small!r}")
        chosen = preferred(problem, tolerance) if small == "auto" and not options and not empty else None
        if chosen is not None:
            chosen_method = METHODS["dense"]
        else:
            # Resolved once here: the adjoint's solves on Aᴴ (= ±A) take the same structure.
            options["structure"] = resolve_structure(problem.operator, structure)
    if empty:
        chosen_method = Method(method, functools.partial(_solve_empty, method))
    if requires_grad(problem, t):
        if out is not None:
            raise ValueError("out= cannot be used when A, B or t require grad (the result would not be differentiable)")
        result, info = differentiable_solve(chosen_method, problem, t, tolerance, options, adjoint)
    else:
        result, info = chosen_method.solve(problem, tolerance, **options)
    info.chosen = chosen
    # One reduction clears the usual result; only a sum that overflows (finite entries near
    # the largest float) takes the elementwise test.
    estimate = info.error_estimate
    overflowed = not bool(torch.isfinite(result.sum())) and not bool(torch.isfinite(result).all())
    if overflowed or (estimate is not None and not math.isfinite(estimate)):
        info.error_estimate = float("inf")
        warnings.warn(
            f"expm_multiply ({method}, {str(problem.dtype).replace('torch.', '')}): the result has NaN or inf "
            "entries or no finite error estimate: exp(tA)B overflowed (|A| is large and its flow grows; "
            "on meshes, slivers or folds). "
            + ("Use float64, shorter times, or repair the mesh." if problem.dtype == torch.float32
               else "Use shorter times or repair the mesh."),
            ExpmOverflowWarning,
            stacklevel=outside_stacklevel(),
        )
    result = problem.shape_result(result)
    return (result, info) if return_info else result


def _solve_empty(name, problem, tol, **options):
    """Method ``name``'s solve of a B with no entries (no columns, or no rows with a 0 × 0 A):
    the empty result, no products.

    The same for every method, whose step and norm logic would reduce over empty blocks.
    """
    estimates = torch.zeros(len(problem.times), dtype=torch.float64)
    return problem.new_result(), ExpmInfo(name, tol, error_estimate=0.0, error_estimates=estimates)


class ExpmOverflowWarning(RuntimeWarning):
    """exp(tA)B overflowed: the result holds NaN or inf entries."""


class ExpmToleranceWarning(UserWarning):
    """The tolerance asked for is below what the dtype can reach (:func:`tolerance_floor`); the floor was used."""


__all__ = [
    "METHODS", "MAX_DENSE_SIZE", "ExpmInfo", "ExpmOverflowWarning", "ExpmToleranceWarning", "Method",
    "SolveMemoryError", "default_tol", "expm_multiply", "release_workspace", "tolerance_floor",
]
