"""Cross-check method: integrate dX/dt = A X with torchdiffeq's ``odeint``."""
import math

import torch

from .info import ExpmInfo
from .norms import real_view


#: max|t| · ‖A‖₁ beyond which the method refuses before it starts: an explicit integrator's
#: steps are about 1/‖A‖ long on a stiff flow, so this many steps at least (hours of products);
#: flows of t = 1 r_M have t‖D_v‖₁ of 50 to 1000 on the shared meshes (163842-vertex sphere: 340).
MAX_STIFFNESS = 1e5
#: Products with A after which the integrator gives up where ‖A‖ is not known (matrix-free A),
#: about 175000 dopri5 steps; ten times what tol = 1e-12 takes at t = 3 r_M on the shared meshes.
MAX_EVALUATIONS = 2**20


class _TooManySteps(Exception):
    """Raised from inside the right-hand side to stop torchdiffeq."""


def _times_power_of_two(X, exponent):
    """X·2^exponent, exact, in two factors (2^exponent alone may leave the float range)."""
    half = exponent // 2
    return X * 2.0**half * 2.0**(exponent - half)


# Options of torchdiffeq's solvers that are times or lengths of time (scaled with the time unit).
_TIME_OPTIONS = ("step_size", "first_step", "grid_points", "jump_t")


def expm_multiply_ode(problem, tol, *, ode_method="dopri5", rtol=None, atol=None, ode_options=None):
    """X(t_i) by numerical integration of dX/dt = A X from X(0) = B.

    Each sweep (positive times, then negative ones) is one ``odeint`` call on the grid
    [0, t_1, t_2, …] ordered away from 0. At extreme times the integration runs in the
    problem's time unit u (:attr:`~.problem.Problem.time_unit`), dY/ds = (uA) Y with
    s = t/u: torchdiffeq's step-size control has absolute constants (a first step of at
    least 1e-6, norms compared with 1e-5 and 1e-15), and squares ‖A·X‖ to choose its first
    step, which overflows at ‖A‖ = 1e200; time-valued ``ode_options`` (``step_size``,
    ``first_step``, ``grid_points``, ``jump_t``) are given in t and converted.

    Parameters
    ----------
    problem : Problem
    tol : float
        Sets the defaults rtol = tol / 100 and atol = rtol · max|B| (1 for B = 0; local error control
        is looser than a global bound, hence the margin).
    ode_method : str
        Any torchdiffeq solver name (``"dopri5"``, ``"rk4"``, …).
    rtol, atol : float, optional
        Passed to ``odeint``.
    ode_options : dict, optional
        Passed to ``odeint`` as ``options`` (e.g. ``{"step_size": 1e-3}`` for ``"rk4"``).

    Returns
    -------
    result : (len(t), n, k) tensor
    info : ExpmInfo
        ``matvecs`` counts right-hand-side evaluations; steps and the error estimate
        are not exposed by torchdiffeq and are None.
    """
    from torchdiffeq import odeint

    operator = problem.operator
    B = problem.B
    # A B whose squares leave the float range (entries of 1e-170, 1e160 or subnormal in
    # float64) is solved as B·2^e with max|B·2^e| near 1, and the samples scaled back: the
    # flow is linear, powers of 2 are exact, and torchdiffeq's step-size control squares
    # the state (its first step underflows to 0 for a subnormal B).
    largest = float(real_view(B).abs().max()) if B.numel() else 0.0
    limits = torch.finfo(B.dtype)
    exponent = 0
    if largest > 0 and not limits.tiny / limits.eps < largest * largest < limits.max * limits.eps:
        exponent = -math.frexp(largest)[1]
        B = _times_power_of_two(B, exponent)
        largest = float(real_view(B).abs().max())
    if rtol is None:
        rtol = tol / 100
    if atol is None:
        atol = rtol * (largest if largest > 0 else 1.0)
    elif exponent:
        atol = math.ldexp(atol, exponent)  # the caller's atol, in the scaled units
    unit = problem.time_unit

    def rate(X):
        if operator.matvecs >= MAX_EVALUATIONS:
            raise _TooManySteps
        # Not in place: a matrix-free A may return a tensor of its own.
        return operator.matmul(X) if unit == 1.0 else operator.matmul(X) * unit

    if unit != 1.0 and ode_options:
        ode_options = {key: value / unit if key in _TIME_OPTIONS else value for key, value in ode_options.items()}
    norm = operator.norm1()
    longest = max(map(abs, problem.times), default=0.0)
    if norm is not None and longest * norm > MAX_STIFFNESS:
        raise ValueError(f"method='ode' is an explicit integrator, and max|t| · ‖A‖₁ = {longest * norm:.3g} (above "
                         f"{MAX_STIFFNESS:g}) would take at least as many steps; use method='krylov'")
    result = problem.new_result()
    for sweep in problem.sweeps:
        grid = torch.tensor([0.0] + [sweep.sign * x / unit for x in sweep.times], dtype=B.dtype.to_real(),
                            device=B.device)
        try:
            trajectory = odeint(
                lambda _, X: rate(X), B, grid, rtol=rtol, atol=atol, method=ode_method, options=ode_options
            )
        except _TooManySteps:
            raise RuntimeError(
                f"torchdiffeq {ode_method} stopped after {MAX_EVALUATIONS} products with A at rtol={rtol:g}: an explicit "
                "integrator needs steps of about 1/‖A‖, so ‖tA‖ is too large (a stiff flow) for it; use method='krylov'"
            ) from None
        except AssertionError as error:
            # torchdiffeq signals a step-size underflow (a stiff or blowing-up flow) by assert.
            raise RuntimeError(
                f"torchdiffeq {ode_method} failed ({error}) at rtol={rtol:g}, atol={atol:g}: the system is too stiff "
                "or its flow blows up for this dtype; use method='krylov', float64 or a looser tolerance"
            ) from None
        for index, value in zip(sweep.indices, trajectory[1:]):
            result[index] = _times_power_of_two(value, -exponent) if exponent else value
    info = ExpmInfo("ode", tol, matvecs=operator.matvecs, accepted_steps=None, rejected_steps=None)
    return result, info
