"""Reference method: X(t_i) = exp(t_i A) · B by dense matrix exponentials (:mod:`.matrix_exponential`), small n only.

The exponential's scaled polynomial is applied to B instead of squared where that is
cheaper (:func:`~.matrix_exponential.matrix_exp_times`).
"""
import torch

from .info import ExpmInfo
from .matrix_exponential import matrix_exp_times

MAX_DENSE_SIZE = 5000
# method="krylov" runs this method instead for a stored A up to this size, while
# len(t)·n³ ≤ SMALL_WORK (one n × n exponential per time; bench_small: at n = 100 with 13
# times Krylov takes half the time of 13 exponentials) ...
SMALL_SIZE = 128
SMALL_WORK = 2e6
# ... and up to this size when max|t|·‖A‖₁ ≥ n (a Krylov basis would need about that many
# blocks) for at most STIFF_TIMES times (Krylov's dense output serves many times at once).
STIFF_SIZE = 1024
STIFF_TIMES = 4
# Entries of the n × n exponentials formed at once (a batch of times).
BATCH_ENTRIES = 2**20


def preferred(problem, tol):
    """Why the dense method beats Krylov on ``problem`` (a sentence), or None.

    At n ≤ ``SMALL_SIZE`` and len(t)·n³ ≤ ``SMALL_WORK`` one small exponential per time
    costs less than the Python overhead of Krylov steps (scipy's suite: n ≤ 40 with up
    to 14 times); for n ≤ ``STIFF_SIZE`` with max|t|·‖A‖₁ ≥ n and at most
    ``STIFF_TIMES`` times, Krylov steps would need a basis about as large as the space.
    Only where the dense method's rounding level ε·max|t|·‖A‖₁ (its error estimate)
    stays below tol / 10, and never for a matrix-free A (densifying takes n products).
    """
    operator = problem.operator
    n = operator.n
    if operator.kind == "operator" or n > STIFF_SIZE or not problem.times:
        return None
    with torch.no_grad():
        stiffness = max(map(abs, problem.times)) * operator.norm1()
    if torch.finfo(problem.dtype).eps * max(1.0, stiffness) > tol / 10:
        return None
    if n <= SMALL_SIZE and len(problem.times) * n**3 <= SMALL_WORK:
        return f"dense: n = {n} <= {SMALL_SIZE}"
    if stiffness >= n and len(problem.times) <= STIFF_TIMES:
        return f"dense: max|t|·‖A‖₁ = {stiffness:.3g} >= n = {n}"
    return None

def expm_multiply_dense(problem, tol, *, max_size=MAX_DENSE_SIZE):
    """exp(t_i A) B with one dense n × n matrix exponential per time (batches of times at once).

    Parameters
    ----------
    problem : Problem
    tol : float
        Recorded only: the scaling-and-squaring exponential works at full precision.
    max_size : int
        Largest n accepted (memory n² and time n³ per output time).

    Returns
    -------
    result : (len(t), n, k) tensor
    info : ExpmInfo
        ``error_estimate`` is the rounding level ε·max(1, ‖t A‖₁) of the exponential.
    """
    operator = problem.operator
    if operator.n > max_size:
        raise ValueError(
            f"method 'dense' forms n x n exponentials and is limited to n <= {max_size} "
            f"(got n = {operator.n}); use method='krylov'"
        )
    result = problem.new_result()
    matrix = operator.to_dense()
    batch = max(1, BATCH_ENTRIES // max(1, operator.n) ** 2)
    for sweep in problem.sweeps:
        for first in range(0, len(sweep.times), batch):
            times = sweep.times[first:first + batch]
            scales = torch.tensor(times, dtype=torch.float64, device=matrix.device).to(matrix.dtype) * sweep.sign
            values = matrix_exp_times(scales[:, None, None] * matrix, problem.B)
            result[sweep.indices[first:first + batch]] = values.to(result.dtype)
    # A matrix-free A has its norm from the matrix its products made.
    norm = 0.0 if not operator.n else operator.norm1() if operator.kind != "operator" else float(matrix.abs().sum(0).max())
    eps = torch.finfo(problem.dtype).eps
    estimates = torch.tensor([eps * max(1.0, abs(t) * norm) for t in problem.times], dtype=torch.float64)
    info = ExpmInfo(
        "dense",
        tol,
        matvecs=operator.matvecs,
        accepted_steps=len(problem.times),
        error_estimate=float(estimates.max()) if len(estimates) else 0.0,
        error_estimates=estimates,
    )
    return result, info
