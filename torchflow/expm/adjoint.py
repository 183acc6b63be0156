r"""Gradients of ``expm_multiply``: a ``torch.autograd.Function`` with an adjoint backward.

The forward runs the chosen solver under no-grad (no tape through its iterations).
For outputs Y_i = exp(t_i A) B and incoming gradients G_i, the backward walks every sweep
of the grid (the times on one side of 0, ordered outward, signed s = ±1, |t_i| = τ_i)
from its last time back to 0 with the adjoint

    λ(σ) = Σ_{τ_j ≥ σ} exp(s (τ_j − σ) Aᵀ) G_j,     y(σ) = exp(s σ A) B,

stepping between consecutive grid times with the same solver on Aᵀ and injecting G_j at
τ_j; then

* ∂B = Σ_sweeps λ(0) + Σ_{t_i = 0} G_i;
* ∂t_i = ⟨G_i, A Y_i⟩;
* ∂A = Σ_sweeps s ∫_0^{τ_last} λ(σ) y(σ)ᵀ dσ, by composite Gauss–Legendre quadrature on
  every interval [τ_{j−1}, τ_j] (τ_0 = 0), kept on A's sparsity pattern for a CSR A.

Each λ step is one solver call on Aᵀ from λ(τ_j) with outputs at the interval's nodes
σ = τ_j − u (u over the node offsets, a set symmetric about h/2) and at u = h, which is
λ(τ_{j−1}); y at the nodes comes from forward calls on A started at the saved outputs, one
call for a chunk of consecutive intervals, and each chunk's λ yᵀ is summed in one
sampled product.

Quadrature order. With Ã = A − μI (μ = tr A / n; the shift cancels in λ yᵀ) and
ρ = max(‖Ã‖₁, ‖Ã‖_∞) ≥ ‖Ã‖₂, the 2Q-th derivative of λ(σ) y(σ)ᵀ is bounded by
(2ρ)^{2Q} max ‖λ‖‖y‖, so Q Gauss nodes on a piece of length η err by at most

    c_Q (2ρη)^{2Q} · η max ‖λ‖‖y‖,   c_Q = (Q!)⁴ / ((2Q + 1) ((2Q)!)³).

Each interval is split into P equal pieces of Q nodes, the pair (P, Q ≤ 32) with the
fewest nodes P·Q for which c_Q (2ρh/P)^{2Q} ≤ tol: the quadrature then meets the solver's
relative tolerance (a bound: ρ overestimates the rate when λ and y are smooth, which costs
nodes, never accuracy).

Zero output gradients (a loss on some outputs only) are not injected: one λ call then
spans several intervals, and nothing is computed beyond the last nonzero G_i. λ and y
calls cover runs of consecutive intervals with at most len(t) nodes (or one interval).

Memory: the saved outputs and B; y and λ at the nodes of one chunk and of the current λ
run, with the operands of the chunk's product, a small multiple of max(len(t), one
interval's nodes) vectors of size n × k; the solver's workspace; the gradient (nnz values
for a CSR A). Nothing grows with the number of solver steps.
"""
import functools
import math

import numpy as np
import torch

from ._checks import Operator, make_problem

MAX_ORDER = 32


@functools.lru_cache(maxsize=None)
def _gauss_legendre(order):
    """Nodes and weights of the ``order``-point Gauss–Legendre rule on [0, 1] (float64 ndarrays)."""
    nodes, weights = np.polynomial.legendre.leggauss(order)
    return (nodes + 1) / 2, weights / 2


@functools.lru_cache(maxsize=None)
def _order_radii(tol):
    """θ_Q = (tol / c_Q)^{1/(2Q)} for Q = 1 … MAX_ORDER: the largest 2ρη that Q nodes resolve."""
    radii = []
    for order in range(1, MAX_ORDER + 1):
        log_c = 4 * math.lgamma(order + 1) - math.log(2 * order + 1) - 3 * math.lgamma(2 * order + 1)
        radii.append(math.exp((math.log(tol) - log_c) / (2 * order)))
    return radii


def quadrature_rule(rate_length, tol):
    """Composite Gauss–Legendre rule on [0, 1] for an interval with ρ·h = ``rate_length``.

    Parameters
    ----------
    rate_length : float
        ρ h, the interval's length times the rate bound ρ (see the module docstring).
    tol : float
        Relative tolerance of the quadrature.

    Returns
    -------
    nodes, weights : (P·Q,) float64 ndarrays
        Sorted nodes in (0, 1) and their weights (summing to 1); the node set is
        symmetric about 1/2 (node q and node P·Q − 1 − q add up to 1).
    """
    best = None
    for order, radius in enumerate(_order_radii(tol), start=1):
        pieces = max(1, math.ceil(2 * rate_length / radius))
        if best is None or pieces * order < best[0] * best[1]:
            best = (pieces, order)
    pieces, order = best
    nodes, weights = _gauss_legendre(order)
    starts = np.arange(pieces)[:, None]
    return ((starts + nodes) / pieces).ravel(), np.tile(weights / pieces, pieces)


class _TransposedOperator:
    """Aᵀ of a matrix-free operator as the vector–Jacobian product of its ``matmul``."""

    def __init__(self, operator):
        self.operator = operator
        self.shape = (operator.n, operator.n)

    def matmul(self, X):
        with torch.enable_grad():
            Z = torch.zeros_like(X, requires_grad=True)
            product = self.operator.matmul(Z)
            if not product.requires_grad:
                raise TypeError(
                    "the gradient with respect to B for a matrix-free A needs Aᵀ, taken as the "
                    "vector-Jacobian product of A.matmul: implement matmul with differentiable torch operations"
                )
            return torch.autograd.grad(product, Z, X)[0]


def _transposed_csr(A):
    """Aᵀ of a CSR matrix as CSR (values copied once)."""
    crow = A.crow_indices()
    rows = torch.repeat_interleave(torch.arange(A.shape[0], device=crow.device), crow[1:] - crow[:-1])
    indices = torch.stack([A.col_indices(), rows])
    return torch.sparse_coo_tensor(indices, A.values(), A.shape, check_invariants=False).coalesce().to_sparse_csr()


class _Adjoint:
    """A (detached), Aᵀ, the rate bound ρ and the accumulated ∂A.

    Parameters
    ----------
    operator : Operator
        The forward's A.
    with_matrix : bool
        Accumulate ∂A (stored A only).
    """

    def __init__(self, operator, with_matrix):
        self.matrix = operator.A.detach() if isinstance(operator.A, torch.Tensor) else operator.A
        self.kind = operator.kind
        self.with_matrix = with_matrix
        if self.kind == "sparse":
            self.transposed = _transposed_csr(self.matrix)
        elif self.kind == "dense":
            self.transposed = self.matrix.T.contiguous()
        else:
            self.transposed = _TransposedOperator(operator)
        if with_matrix:
            self.grad = torch.zeros_like(self.matrix.values() if self.kind == "sparse" else self.matrix)
            # ρ = max(‖Ã‖₁, ‖Ãᵀ‖₁) with the shift μ = tr(A) / n that cancels in λ yᵀ.
            n = operator.n
            shift = float(operator.trace()) / n if n else 0.0
            norms = [float(Operator(M).shifted_norm1(shift)) if n else 0.0 for M in (self.matrix, self.transposed)]
            self.rate = max(norms)

    def accumulate(self, lam, y, weights):
        """∂A += Σ_q weights_q λ_q y_qᵀ (on the pattern for a sparse A); λ, y: (N, n, k)."""
        n = lam.shape[1]
        weighted = (lam * weights[:, None, None]).permute(1, 0, 2).reshape(n, -1)
        columns = y.permute(1, 0, 2).reshape(n, -1)
        if self.kind == "sparse":
            # A sampled dense-dense product: only the stored entries of λ yᵀ are formed.
            self.grad += torch.sparse.sampled_addmm(self.matrix, weighted, columns.T, beta=0.0).values()
        else:
            self.grad += weighted @ columns.T


class _Setting:
    """What the Function needs besides tensors: the validated problem and the solver call."""

    def __init__(self, problem, solver, tol, options):
        self.problem = problem
        self.solver = solver
        self.tol = tol
        self.options = options
        self.info = None

    def solve(self, A, X, times):
        """exp(t_i A) X for the grid ``times`` with the forward's solver: (len(times), rows, k)."""
        return self.solver(make_problem(A, X, times), self.tol, **self.options)[0]

    def sweep(self, adjoint, sweep, G, Y, B, injected):
        """λ(0) of one sweep (n, k); adds the sweep's share of ∂A to ``adjoint.grad``.

        ``injected[i]`` tells whether G_i ≠ 0: λ is zero beyond the last injection, and
        one solver call carries it across grid times without one.
        """
        sign = sweep.sign
        starts = [0.0] + sweep.times[:-1]
        lengths = [end - start for start, end in zip(starts, sweep.times)]
        lam = torch.zeros_like(B)
        active = [i for i in range(len(lengths)) if injected[sweep.indices[i]]]
        if not active:
            return lam
        empty = (np.zeros(0), np.zeros(0))
        rules = [quadrature_rule(adjoint.rate * h, self.tol) if adjoint.with_matrix else empty for h in lengths]
        budget = len(self.problem.times)

        def extent(last, may_cross):
            """First interval of a run ending at ``last``: ≤ ``budget`` nodes (or one interval)."""
            first, count = last, len(rules[last][0])
            while first > 0 and may_cross(first - 1) and count + len(rules[first - 1][0]) <= budget:
                first -= 1
                count += len(rules[first][0])
            return first

        lam_nodes, y_nodes = {}, {}
        for i in range(active[-1], -1, -1):
            if i not in lam_nodes:
                lam = lam + G[sweep.indices[i]]
                first = extent(i, lambda j: not injected[sweep.indices[j]])
                # Offsets u = τ_i − σ, ascending; the node set is symmetric, so interval j's
                # nodes read (τ_i − τ_j) + h_j x in reverse order of σ.
                end = sweep.times[i]
                run = range(i, first - 1, -1)
                offsets = [sign * (end - sweep.times[j] + lengths[j] * x) for j in run for x in rules[j][0]]
                out = self.solve(adjoint.transposed, lam, offsets + [sign * (end - starts[first])])
                lam = out[-1]
                parts = torch.split(out[:-1], [len(rules[j][0]) for j in run])
                lam_nodes.update(zip(run, (part.flip(0) for part in parts)))
            if not adjoint.with_matrix:
                continue
            if i not in y_nodes:
                chunk = range(extent(i, lambda j: True), i + 1)
                offsets = [sign * (starts[j] - starts[chunk[0]] + lengths[j] * x) for j in chunk for x in rules[j][0]]
                out = self.solve(adjoint.matrix, Y[sweep.indices[chunk[0] - 1]] if chunk[0] else B, offsets)
                y_nodes.update(zip(chunk, torch.split(out, [len(rules[j][0]) for j in chunk])))
            if i == chunk[0]:
                # One sampled product for the whole chunk: its cost is mostly per call.
                weights = np.concatenate([sign * lengths[j] * rules[j][1] for j in chunk])
                adjoint.accumulate(
                    torch.cat([lam_nodes.pop(j) for j in chunk]),
                    torch.cat([y_nodes.pop(j) for j in chunk]),
                    torch.as_tensor(weights, dtype=B.dtype, device=B.device),
                )
        return lam


class _ExpmMultiply(torch.autograd.Function):
    """Y = exp(t_i A) B on the grid, (len(t), n, k), differentiable in A's values, B and t.

    ``matrix`` is A's values (CSR), the dense A, or None (matrix-free); the solver reads
    the same data through ``setting.problem``, these inputs only place it in the graph.
    """

    @staticmethod
    def forward(ctx, setting, matrix, B, times):
        result, setting.info = setting.solver(setting.problem, setting.tol, **setting.options)
        ctx.setting = setting
        ctx.save_for_backward(B, result)
        return result

    @staticmethod
    def backward(ctx, G):
        # Grad mode is on here only under create_graph=True. torch's once_differentiable
        # would return these gradients as constants when G itself needs no grad, which
        # makes Hessian-vector products silently wrong; refuse instead.
        if torch.is_grad_enabled():
            raise RuntimeError(
                "expm_multiply supports first derivatives only: double backward (backward or "
                "autograd.grad with create_graph=True through expm_multiply) is not implemented"
            )
        setting = ctx.setting
        problem = setting.problem
        operator = problem.operator
        B, Y = ctx.saved_tensors
        _, need_matrix, need_B, need_t = ctx.needs_input_grad
        grad_matrix = grad_B = grad_t = None
        if need_t:
            grad_t = torch.stack([(G[i] * operator.matmul(Y[i])).sum() for i in range(len(problem.times))])
        if need_matrix or need_B:
            adjoint = _Adjoint(operator, need_matrix)
            grad_B = torch.zeros_like(B)
            for i in problem.zero_indices:
                grad_B += G[i]
            injected = G.reshape(len(G), -1).ne(0).any(1).tolist()
            for sweep in problem.sweeps:
                grad_B += setting.sweep(adjoint, sweep, G, Y, B, injected)
            if need_matrix:
                grad_matrix = adjoint.grad
        return None, grad_matrix, grad_B if need_B else None, grad_t


def requires_grad(problem, t):
    """Whether autograd must see this call: grad mode is on and A, B or t requires grad."""
    A = problem.operator.A
    tensors = [problem.B, t] + ([A] if isinstance(A, torch.Tensor) else [])
    return torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors)


def differentiable_solve(solver, problem, t, tol, options):
    """Run ``solver`` on ``problem`` through :class:`_ExpmMultiply`.

    Parameters
    ----------
    solver : callable
        A method of the registry, ``solver(problem, tol, **options) -> (result, info)``.
    problem : Problem
    t : float, sequence or tensor
        The caller's times (a tensor that requires grad gets ∂t).
    tol : float
    options : dict

    Returns
    -------
    result : (len(t), n, k) tensor, connected to A's values (CSR) or A (dense), B and t
    info : ExpmInfo of the forward solve
    """
    operator = problem.operator
    if operator.kind == "sparse":
        matrix = operator.A.values()
    elif operator.kind == "dense":
        matrix = operator.A
    else:
        matrix = None
    times = t.reshape(-1) if isinstance(t, torch.Tensor) else None
    setting = _Setting(problem, solver, tol, options)
    result = _ExpmMultiply.apply(setting, matrix, problem.B, times)
    return result, setting.info
