r"""The solver's adjoint: λ carried down every sweep by the forward's method on Aᵀ.

For outputs Y_i = exp(t_i A) B with gradients G_i, on a sweep of sign s (|t_i| = τ_i)

    λ(σ) = Σ_{τ_j ≥ σ} exp(s (τ_j − σ) Aᵀ) G_j,   ∂B = Σ_sweeps λ(0) + Σ_{t_i = 0} G_i,

and ∂A = Σ_sweeps s ∫_0^{τ_last} λ(σ) y(σ)ᵀ dσ (every ᵀ is ᴴ for complex A). λ jumps by
G_j at every τ_j with G_j ≠ 0 and is smooth between, so one solve on Aᵀ (a *path*)
carries it from one injection down to the next (or to 0), and nothing is computed beyond
the last nonzero G_j. ∂A comes from :mod:`.krylov_gradient` when the forward recorded its
steps, else from :mod:`.quadrature_gradient`.
"""
import torch

from .krylov_gradient import KrylovIntegral, LambdaSteps
from .problem import trusted_problem
from .quadrature_gradient import NodeQuadrature, SolvedPath


class SolverAdjoint:
    """∂B (returned) and ∂A (added to ``adjoint.grad``) by solves with the forward's method.

    Parameters
    ----------
    method : Method
        The forward's method; its ``solve`` runs on Aᵀ with the forward's ``tol`` and ``options``.
    tol : float
    options : dict
    trajectory : Trajectory or None
        The forward's recorded steps (methods with ``method.records_steps``).
    """

    def __init__(self, method, tol, options, trajectory):
        self.method = method
        self.tol = tol
        self.options = options
        self.trajectory = trajectory

    def gradient(self, adjoint, problem, G, Y, B, injected):
        """∂B (n, k) for output gradients G and outputs Y, (len(t), n, k); ``injected[i]``: G_i ≠ 0."""
        grad_B = torch.zeros_like(B)
        for i in problem.zero_indices:
            grad_B += G[i]
        budget = max(len(problem.times), 1)
        for sweep in problem.sweeps:
            grad_B += self._sweep(adjoint, sweep, G, Y, B, injected, budget)
        return grad_B

    def _solve(self, operator, X, times, observer=None):
        """exp(t_i M) X on the grid ``times`` for a validated Operator M and (n, k) X."""
        options = self.options if observer is None else dict(self.options, observer=observer)
        return self.method.solve(trusted_problem(operator, X, times), self.tol, **options)[0]

    def _integral(self, adjoint, sweep, B, Y, budget):
        """The ∂A accumulator of a sweep: exact on recorded steps, by quadrature otherwise."""
        if self.trajectory is not None:
            return KrylovIntegral(adjoint, self.trajectory, sweep.sign, self.tol)
        anchors = [(0.0, B)] + [(time, Y[index]) for time, index in zip(sweep.times, sweep.indices)]
        y_path = SolvedPath(self._solve, adjoint.operator, sweep.sign, anchors)
        return NodeQuadrature(adjoint, y_path, sweep.sign, self.tol, budget)

    def _propagate(self, adjoint, integral, lam, sign, anchor, intervals):
        """λ at the bottom of ``intervals`` (grid intervals (low, high), descending from
        ``anchor``) from λ(anchor) = ``lam``, adding ∫ λ yᵀ over them to ∂A.

        A recorded forward integrates each λ step while its basis is in place; otherwise
        λ is read at the quadrature nodes off a :class:`SolvedPath`.
        """
        span = anchor - intervals[-1][0]
        operator = adjoint.transposed_operator
        if self.trajectory is not None:
            observer = None if integral is None else LambdaSteps(integral, anchor)
            lam = self._solve(operator, lam, [sign * span], observer)[-1]
            if integral is not None:
                integral.passed(intervals[-1][0])
            return lam
        path = SolvedPath(self._solve, operator, sign, [(0.0, lam)])
        if integral is not None:
            integral.add(path, anchor, intervals)
        return path.values([span])[..., 0]

    def _sweep(self, adjoint, sweep, G, Y, B, injected, budget):
        """λ(0) of one sweep (n, k); adds the sweep's share of ∂A to ``adjoint.grad``."""
        starts = [0.0] + sweep.times[:-1]
        here = [i for i, index in enumerate(sweep.indices) if injected[index]]
        if not here:
            return torch.zeros_like(B)
        integral = self._integral(adjoint, sweep, B, Y, budget) if adjoint.with_matrix else None
        lam = None
        for i, below in zip(reversed(here), list(reversed(here))[1:] + [-1]):
            lam = G[sweep.indices[i]] if lam is None else lam + G[sweep.indices[i]]
            intervals = [(starts[j], sweep.times[j]) for j in range(i, below, -1)]
            lam = self._propagate(adjoint, integral, lam, sweep.sign, sweep.times[i], intervals)
        if integral is not None:
            integral.finish()
        return lam
