r"""Truncated Taylor series with scaling, after Al-Mohy & Higham (2011), with a tolerance.

Between consecutive grid times (distance Δ) the step exp(ΔA) is split into s substeps,
each a Taylor polynomial of degree ≤ m of the shifted matrix A − μI (μ = tr(A)/n):

    X ← e^{μΔ/s} Σ_{j=0}^{m} ((Δ/s)(A − μI))^j X / j!,

stopping the sum early once the last two terms are below the substep's tolerance.
(m, s) minimise the products m·s subject to Δ‖A − μI‖₁/s ≤ θ_m(tol) and ≤ log(tol / 10ε) (terms of size up to
e^θ cancel, so rounding grows like ε e^θ), where θ_m is the
largest θ whose backward-error bound h̃_{m+1}(θ)/θ, from the power series of
log(e^{−x} T_m(x)) with its coefficients in absolute value, stays below the tolerance.

Compared with scipy's ``expm_multiply`` on a grid: every interval, the first one
included, gets parameters from its own length; the norm of the step is |Δ|‖A‖ for
either time direction (the grid is walked from 0 outward); each product is computed
once.  Only the 1-norm ‖A − μI‖₁ is used (no ‖A^p‖^{1/p} refinement), which can cost
extra products, never accuracy, for non-normal A.
"""
import functools
import math

import torch

from .info import ExpmInfo
from .norms import column_norms, in_float_range

MAX_DEGREE = 55
#: Substeps per interval beyond which the method refuses: a million is hours of products on
#: any matrix, and ‖tA‖ that large (1e6 θ) is a sign of a wrong t or A.
MAX_SUBSTEPS = 2**20
# Degrees beyond m + 1 kept in the backward-error series: enough for θ up to ~40.
_SERIES_EXTRA = 150


def _multiply_series(p, q, degree):
    """Product of two power series truncated at ``degree`` (coefficient vectors, float64)."""
    indices = torch.arange(len(p))
    product = torch.zeros(2 * len(p) - 1, dtype=torch.float64)
    product.index_add_(0, (indices[:, None] + indices[None, :]).flatten(), (p[:, None] * q[None, :]).flatten())
    return product[: degree + 1]


def _backward_error_series(m):
    """|coefficients| of log(e^{−x} T_m(x)) = Σ_k c_k x^k, degrees 0 … m + 1 + _SERIES_EXTRA."""
    degree = m + 1 + _SERIES_EXTRA
    k = torch.arange(degree + 1, dtype=torch.float64)
    inverse_factorials = torch.exp(-torch.lgamma(k + 1))
    taylor = torch.where(k <= m, inverse_factorials, 0.0)
    q = _multiply_series(inverse_factorials * (-1.0) ** k, taylor, degree)
    q[: m + 1] = 0.0  # e^{−x} T_m(x) = 1 + O(x^{m+1}); lower coefficients are rounding
    logarithm = torch.zeros_like(q)
    power = q.clone()
    for j in range(1, degree // (m + 1) + 1):
        logarithm += (-1.0) ** (j + 1) * power / j
        power = _multiply_series(power, q, degree)
    return logarithm.abs()


@functools.lru_cache(maxsize=None)
def _series_table(max_degree):
    """(max_degree, D) table of the backward-error series of every m = 1 … max_degree."""
    width = max_degree + 2 + _SERIES_EXTRA
    table = torch.zeros((max_degree, width), dtype=torch.float64)
    for m in range(1, max_degree + 1):
        series = _backward_error_series(m)
        table[m - 1, : len(series)] = series
    return table


@functools.lru_cache(maxsize=None)
def thetas(tol_exponent, max_degree=MAX_DEGREE):
    """θ_m, m = 1 … max_degree, for tol = 2**tol_exponent: largest θ with h̃_{m+1}(θ)/θ ≤ tol.

    Bisection on log θ in [1e-20, 40], all m at once.
    """
    table = _series_table(max_degree)
    powers = torch.arange(table.shape[1], dtype=torch.float64) - 1
    low = torch.full((max_degree,), math.log(1e-20), dtype=torch.float64)
    high = torch.full((max_degree,), math.log(40.0), dtype=torch.float64)
    for _ in range(60):
        middle = (low + high) / 2
        bound = (table[:, 1:] * torch.exp(middle[:, None] * powers[None, 1:])).sum(1)
        admissible = bound <= 2.0**tol_exponent
        low = torch.where(admissible, middle, low)
        high = torch.where(admissible, high, middle)
    return torch.exp(low).tolist()


def parameters(norm, tol, max_theta, max_degree=MAX_DEGREE):
    """(m, s) minimising m·s with norm/s ≤ min(θ_m(tol), max_theta); (0, 1) for a zero step."""
    if norm == 0:
        return 0, 1
    if not norm <= torch.finfo(torch.float64).max / 2**60:
        raise ValueError(f"‖tA‖₁ = {norm:.3g} is beyond what method='taylor' can step through; use a smaller t")
    exponent = math.floor(math.log2(tol))  # round tol down to a power of 2 for the cache
    best = None
    for m, theta_m in enumerate(thetas(exponent, max_degree), start=1):
        bound = min(theta_m, max_theta)
        s = max(1, math.ceil(norm / bound))
        if best is None or m * s < best[0] * best[1]:
            best = (m, s)
    return best


def expm_multiply_taylor(problem, tol, *, max_degree=MAX_DEGREE):
    """exp(t_i A) B on the grid by truncated Taylor steps between grid times.

    Parameters
    ----------
    problem : Problem
    tol : float
        Relative tolerance; each substep of length δ on a sweep of length L gets tol·δ/L.
    max_degree : int
        Largest Taylor degree m.

    Returns
    -------
    result : (len(t), n, k) tensor
    info : ExpmInfo
        ``error_estimate`` sums, over substeps, the last two terms kept (the truncation
        test) and ε max‖term‖ (rounding of the sum), times e^{μδ}, relative to the
        largest column norm met.
    """
    operator = problem.operator
    if operator.kind == "operator":
        raise TypeError("method 'taylor' needs ‖A‖₁ and tr(A): pass A as a tensor, or use method='krylov'")
    n, k = problem.B.shape
    shift = operator.trace() / n if n else torch.zeros((), dtype=problem.dtype)
    norm = float(operator.shifted_norm1(shift)) if n else 0.0
    eps = torch.finfo(problem.dtype).eps
    # Terms of a substep of norm θ sum to up to e^θ‖X‖ and cancel: keep ε e^θ below tol/10.
    max_theta = max(math.log(tol / (10 * eps)), 0.5)
    result = problem.new_result()
    estimates = torch.zeros(len(problem.times), dtype=torch.float64)
    info = ExpmInfo("taylor", tol)
    for sweep in problem.sweeps:
        X = problem.B
        reference = column_norms(X)
        accumulated = torch.zeros_like(reference)
        previous = 0.0
        for time, index in zip(sweep.times, sweep.indices):
            interval = time - previous
            previous = time
            substep_tol = tol * interval / sweep.times[-1]
            degree, substeps = parameters(interval * norm, substep_tol, max_theta, max_degree)
            if substeps > MAX_SUBSTEPS:
                raise ValueError(f"method='taylor' would take {substeps:.3g} substeps for ‖tA‖₁ = {interval * norm:.3g} "
                                 f"(at most {MAX_SUBSTEPS}); use method='krylov', or a smaller t")
            h = sweep.sign * interval / substeps
            growth = torch.exp(h * shift)
            for _ in range(substeps):
                # The terms' norms are summed as they are (no rescaling pass, no host sync
                # each) where the substep's start X has its norms in the float range: terms
                # whose squares then underflow are negligible beside it.
                rescale = not in_float_range(X)
                F = X
                term = X
                last = column_norms(term, rescale)
                largest_term = last.clone()
                truncation = torch.zeros_like(last)  # stays 0 for a zero step (degree 0)
                for j in range(1, degree + 1):
                    term = (h / j) * (operator.matmul(term) - shift * term)
                    F = F + term
                    current = column_norms(term, rescale)
                    largest_term = torch.maximum(largest_term, current)
                    truncation = last + current
                    size = column_norms(F, rescale)
                    if bool((truncation <= substep_tol / substeps * size).all()):
                        break
                    last = current
                X = growth * F
                info.accepted_steps += 1
                accumulated += growth.abs().to(torch.float64) * (truncation + eps * largest_term)
                reference = torch.maximum(reference, column_norms(X))
            result[index] = X
            estimates[index] = float((accumulated / torch.where(reference > 0, reference, 1.0)).max())
    info.matvecs = operator.matvecs
    info.error_estimates = estimates
    info.error_estimate = float(estimates.max()) if len(estimates) else 0.0
    return result, info
