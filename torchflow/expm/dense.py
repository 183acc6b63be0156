"""Reference method: X(t_i) = torch.linalg.matrix_exp(t_i A) · B, for small n only."""
import torch

from .info import ExpmInfo

MAX_DENSE_SIZE = 5000


def expm_multiply_dense(problem, tol, *, max_size=MAX_DENSE_SIZE):
    """exp(t_i A) B with one dense n × n matrix exponential per time.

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
    for sweep in problem.sweeps:
        for time, index in zip(sweep.times, sweep.indices):
            result[index] = torch.linalg.matrix_exp((sweep.sign * time) * matrix) @ problem.B
    norm = float(matrix.abs().sum(0).max()) if operator.n else 0.0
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
