"""Cross-check method: integrate dX/dt = A X with torchdiffeq's ``odeint``."""
from .info import ExpmInfo


def expm_multiply_ode(problem, tol, *, ode_method="dopri5", rtol=None, atol=None, ode_options=None):
    """X(t_i) by numerical integration of dX/dt = A X from X(0) = B.

    Each sweep (positive times, then negative ones) is one ``odeint`` call on the grid
    [0, t_1, t_2, …] ordered away from 0.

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
    import torch
    from torchdiffeq import odeint

    operator = problem.operator
    B = problem.B
    if rtol is None:
        rtol = tol / 100
    if atol is None:
        scale = float(B.abs().max()) if B.numel() else 0.0
        atol = rtol * (scale if scale > 0 else 1.0)
    result = problem.new_result()
    for sweep in problem.sweeps:
        grid = torch.tensor([0.0] + [sweep.sign * x for x in sweep.times], dtype=B.dtype.to_real(), device=B.device)
        try:
            trajectory = odeint(
                lambda _, X: operator.matmul(X), B, grid, rtol=rtol, atol=atol, method=ode_method, options=ode_options
            )
        except AssertionError as error:
            # torchdiffeq signals a step-size underflow (a stiff or blowing-up flow) by assert.
            raise RuntimeError(
                f"torchdiffeq {ode_method} failed ({error}) at rtol={rtol:g}, atol={atol:g}: the system is too stiff "
                "or its flow blows up for this dtype; use method='krylov', float64 or a looser tolerance"
            ) from None
        for index, value in zip(sweep.indices, trajectory[1:]):
            result[index] = value
    info = ExpmInfo("ode", tol, matvecs=operator.matvecs, accepted_steps=None, rejected_steps=None)
    return result, info
