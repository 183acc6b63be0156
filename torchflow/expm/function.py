r"""Gradients of ``expm_multiply``: the ``torch.autograd.Function`` and the choice of backward.

The forward runs the chosen method untaped (no tape through its iterations). For outputs
Y_i = exp(t_i A) B with incoming gradients G_i the backward gives

* ∂t_i = Re⟨G_i, A Y_i⟩ (t is real);
* ∂B and ∂A by the Chebyshev adjoint (:mod:`.chebyshev`: 2d products whatever the
  number of outputs with a gradient; stored real A) or by the solver's adjoint
  (:mod:`.solver_adjoint`: solves on Aᵀ from every output with a nonzero gradient down
  to the previous one), as :meth:`Setting.chebyshev_plan` decides.

Complex A or B: every ᵀ is ᴴ, torch's convention for complex autograd (the same
gradients as differentiating ``torch.linalg.matrix_exp(t A) @ B``); a real operand
promoted to complex gets the real part. ∂A of a CSR A stays on A's pattern (nnz values).
"""
import torch

from . import chebyshev
from .adjoint_operator import AdjointOperator
from .solver_adjoint import SolverAdjoint

ADJOINTS = ("auto", "chebyshev", "solver")


class Setting:
    """What the Function needs besides tensors: the validated problem, the method and its
    call, the choice of adjoint, and what the forward left for the backward."""

    def __init__(self, problem, method, tol, options, adjoint="auto"):
        self.problem = problem
        self.method = method
        self.tol = tol
        self.options = options
        self.adjoint = adjoint
        self.info = None
        self.trajectory = None

    def forward(self):
        """The forward solve; a method that records its steps keeps them (``trajectory``)."""
        if self.method.records_steps:
            self.trajectory = self.method.trajectory()
            result, self.info = self.method.solve(self.problem, self.tol, observer=self.trajectory, **self.options)
        else:
            result, self.info = self.method.solve(self.problem, self.tol, **self.options)
        return result

    def chebyshev_plan(self, adjoint, injected):
        """The :class:`~.chebyshev.ChebyshevPlan` of the backward, or None for the solver's adjoint.

        ``"auto"`` takes the Chebyshev adjoint for a stored real A when its degree d is
        at most ``chebyshev.DEGREE_MAX`` and, after a recorded (Krylov) forward of m
        products with P nonzero output gradients, d ≤ m + 7·P: the Krylov adjoint costs
        one λ solve over the sweep plus about 12 products and their ∂A integrals per
        further output, the Chebyshev adjoint 2d products without orthogonalisation
        (calibrated on D_v: break-even at P ≈ 3 for 10242 vertices, P ≈ 8 for 163842).
        """
        if self.adjoint == "solver" or adjoint.kind == "operator" or adjoint.matrix.dtype.is_complex:
            return None
        times = [time for time, nonzero in zip(self.problem.times, injected) if nonzero]
        box = chebyshev.field_of_values_box(adjoint.matrix, adjoint.transposed)
        found = chebyshev.plan(box, times, self.tol, adjoint.with_matrix)
        if self.adjoint == "chebyshev":
            if found is None:
                raise RuntimeError(
                    f"adjoint='chebyshev': no Chebyshev degree up to {chebyshev.SERIES_MAX} meets tol "
                    f"{self.tol:g} on the field-of-values box {box} of A over |t| ≤ {max(map(abs, times)):g}; "
                    "use adjoint='solver'"
                )
            return found
        if found is None or found.degree > chebyshev.DEGREE_MAX:
            return None
        if self.trajectory is not None and found.degree > self.info.matvecs + 7 * len(times):
            return None
        return found

    def release(self):
        """Hand the forward's recorded bases back to the workspace pool."""
        if self.trajectory is not None:
            self.trajectory.release()


class _ExpmMultiply(torch.autograd.Function):
    """Y = exp(t_i A) B on the grid, (len(t), n, k), differentiable in A's values, B and t.

    ``matrix`` is A's values (CSR), the dense A, or None (matrix-free); the solver reads
    the same data through ``setting.problem``, these inputs only place it in the graph.
    """

    @staticmethod
    def forward(ctx, setting, matrix, B, times):
        result = setting.forward()
        ctx.setting = setting
        ctx.save_for_backward(B, result)
        return result

    @staticmethod
    def backward(ctx, G):
        # Grad mode is on here only under create_graph=True. torch's once_differentiable
        # would return these gradients as constants when G itself needs no grad, which
        # makes Hessian-vector products silently wrong; refuse instead.
        if torch.is_grad_enabled():
            raise NotImplementedError(
                "expm_multiply supports first derivatives only: double backward (backward or "
                "autograd.grad with create_graph=True through expm_multiply) is not implemented; "
                "for second-order information use finite differences of gradients"
            )
        setting = ctx.setting
        problem = setting.problem
        operator = problem.operator
        B, Y = ctx.saved_tensors
        _, need_matrix, need_B, need_t = ctx.needs_input_grad
        grad_matrix = grad_B = grad_t = None
        if need_t:
            # Re⟨G_i, A Y_i⟩: t is real (torch's convention for a real input of a complex map).
            grad_t = torch.stack([(G[i].conj() * operator.matmul(Y[i])).real.sum() for i in range(len(problem.times))])
        if need_matrix or need_B:
            adjoint = AdjointOperator(operator, need_matrix)
            injected = G.reshape(len(G), -1).ne(0).any(1).tolist()
            plan = setting.chebyshev_plan(adjoint, injected) if any(injected) else None
            setting.info.adjoint = "solver" if plan is None else f"chebyshev (degree {plan.degree})"
            if plan is not None:
                setting.release()
                indices = [i for i, nonzero in enumerate(injected) if nonzero]
                sources = G if len(indices) == len(G) else G[indices]
                grad_B = chebyshev.chebyshev_adjoint(adjoint, plan, B, sources, [problem.times[i] for i in indices])
            else:
                solver_adjoint = SolverAdjoint(setting.method, setting.tol, setting.options, setting.trajectory)
                grad_B = solver_adjoint.gradient(adjoint, problem, G, Y, B, injected)
            setting.release()
            if need_matrix:
                grad_matrix = adjoint.grad
        return None, grad_matrix, grad_B if need_B else None, grad_t


def requires_grad(problem, t):
    """Whether autograd must see this call: grad mode is on and A, B or t requires grad."""
    A = problem.operator.A
    tensors = [problem.B, t] + ([A] if isinstance(A, torch.Tensor) else [])
    return torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors)


def differentiable_solve(method, problem, t, tol, options, adjoint="auto"):
    """Run ``method`` on ``problem`` through :class:`_ExpmMultiply`.

    Parameters
    ----------
    method : Method
        A method of the registry.
    problem : Problem
    t : float, sequence or tensor
        The caller's times (a tensor that requires grad gets ∂t).
    tol : float
    options : dict
    adjoint : {"auto", "chebyshev", "solver"}
        Which backward runs (see :func:`~torchflow.expm.expm_multiply`).

    Returns
    -------
    result : (len(t), n, k) tensor, connected to A's values (CSR) or A (dense), B and t
    info : ExpmInfo of the forward solve
    """
    operator = problem.operator
    if operator.kind == "sparse":
        matrix = operator.A.values() if operator.promoted_values is None else operator.promoted_values
    elif operator.kind == "dense":
        matrix = operator.A
    else:
        matrix = None
    times = t.reshape(-1) if isinstance(t, torch.Tensor) else None
    setting = Setting(problem, method, tol, options, adjoint)
    result = _ExpmMultiply.apply(setting, matrix, problem.B, times)
    return result, setting.info
