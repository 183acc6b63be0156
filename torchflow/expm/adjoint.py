r"""Gradients of ``expm_multiply``: a ``torch.autograd.Function`` with an adjoint backward.

The forward runs the chosen solver under no-grad (no tape through its iterations).
The backward is either the Chebyshev adjoint (:mod:`.chebyshev`, 2d products whatever
the number of outputs with a gradient; chosen by :meth:`_Setting.chebyshev_plan`) or
the solver's adjoint described here. For outputs Y_i = exp(t_i A) B and incoming
gradients G_i, the solver's adjoint walks every sweep
of the grid (the times on one side of 0, ordered outward, signed s = ±1, |t_i| = τ_i)
from its last time back to 0 with the adjoint

    λ(σ) = Σ_{τ_j ≥ σ} exp(s (τ_j − σ) Aᵀ) G_j,     y(σ) = exp(s σ A) B,

and then

* ∂B = Σ_sweeps λ(0) + Σ_{t_i = 0} G_i;
* ∂t_i = ⟨G_i, A Y_i⟩;
* ∂A = Σ_sweeps s ∫_0^{τ_last} λ(σ) y(σ)ᵀ dσ, kept on A's sparsity pattern for a CSR A.

Complex A or B: every ᵀ above and below is the conjugate transpose ᴴ and
∂t_i = Re⟨G_i, A Y_i⟩ (t is real), which is torch's convention for complex autograd
(the gradient of a real loss L is ∂L/∂z̄ up to the factor 2: the same as differentiating
``torch.linalg.matrix_exp(t A) @ B``); a real operand promoted to complex gets the real
part. The Chebyshev adjoint is real-only: ``"auto"`` takes the solver's adjoint.

λ paths. λ jumps by G_j at every τ_j with G_j ≠ 0 and is smooth between: one solver call
on Aᵀ (a *path*) carries it from one such injection down to the next (or to 0), and
nothing is computed beyond the last nonzero G_j, so a loss on the last output alone
costs one path over the whole sweep.

∂A, Krylov forward (the default). The forward keeps its steps (a
:class:`~.krylov.Trajectory`: the last basis of each sweep, the start block of every
step), and each λ path is a Krylov solve that keeps its own. On a piece where y and λ
each come from one basis, y = Σ_i c_i(σ) V_i and λ = Σ_l d_l(σ) W_l with coefficient
vectors that follow small linear recurrences, and ∫ d cᵀ dσ is one Van Loan exponential
(see :class:`_KrylovIntegral`): the integral is exact up to the Krylov tolerance, without
quadrature, and costs one GEMM per λ basis and one sampled product per forward step.

∂A, other methods. Composite Gauss–Legendre quadrature on every grid interval, with y
and λ solved at the nodes from the nearest known state (saved outputs, the path's last
read) and one sampled product per chunk of about len(t) nodes. Quadrature order: with
Ã = A − μI (μ = tr A / n; the shift cancels in λ yᵀ) and ρ = max(‖Ã‖₁, ‖Ã‖_∞) ≥ ‖Ã‖₂,
the 2Q-th derivative of λ(σ) y(σ)ᵀ is bounded by (2ρ)^{2Q} max ‖λ‖‖y‖, so Q Gauss nodes
on a piece of length η err by at most

    c_Q (2ρη)^{2Q} · η max ‖λ‖‖y‖,   c_Q = (Q!)⁴ / ((2Q + 1) ((2Q)!)³).

Each interval is split into P equal pieces of Q nodes, the pair (P, Q ≤ 32) with the
fewest nodes P·Q for which c_Q (2ρh/P)^{2Q} ≤ tol (a bound: ρ overestimates the rate
when λ and y are smooth, which costs nodes, never accuracy).

Memory: the saved outputs and B; for a Krylov forward one basis per sweep, the start
blocks of its steps, the current λ path's basis and Λ (the size of one forward basis);
otherwise y and λ at the nodes of one chunk, a small multiple of len(t) blocks of n × k;
the gradient (nnz values for a CSR A). Nothing grows with the number of Krylov products.
"""
import bisect
import functools
import math

import numpy as np
import torch

from ..operators._sparse import unchecked_csr
from . import chebyshev, workspace
from ._checks import Operator, trusted_problem
from .krylov import Trajectory, expm_multiply_krylov

ADJOINTS = ("auto", "chebyshev", "solver")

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


class _TransposedPattern:
    """The CSR pattern of Aᵀ and the permutation that carries A's values onto it.

    The last pattern is kept (``last``): a training loop or a benchmark calls with new
    values on the same pattern (``CovariantDerivative`` reuses its indices), and a hit,
    checked by comparing the indices, turns the sort into one gather of the values.
    """

    last = None

    def __init__(self, crow, col, n):
        rows = torch.repeat_interleave(torch.arange(n, device=crow.device), (crow[1:] - crow[:-1]).long())
        self.crow, self.col = crow, col
        self.order = torch.argsort(col.long() * n + rows, stable=True)
        self.transposed_col = rows[self.order]
        counts = torch.bincount(col.long(), minlength=n)
        self.transposed_crow = torch.cat([counts.new_zeros(1), torch.cumsum(counts, 0)])

    @classmethod
    def of(cls, A):
        crow, col = A.crow_indices(), A.col_indices()
        last = cls.last
        if not (
            last is not None and last.crow.shape == crow.shape and last.col.shape == col.shape
            and last.crow.device == crow.device and torch.equal(last.crow, crow) and torch.equal(last.col, col)
        ):
            cls.last = last = cls(crow, col, A.shape[0])
        return last


def _transposed_csr(A):
    """Aᴴ (Aᵀ for real A) of a CSR matrix as CSR with sorted indices (values copied once)."""
    pattern = _TransposedPattern.of(A)
    values = A.values()[pattern.order]
    return unchecked_csr(
        pattern.transposed_crow, pattern.transposed_col, values.conj_physical() if values.is_complex() else values,
        A.shape,
    )


def _trusted_operator(matrix, like):
    """``matrix`` as an :class:`Operator` with the dtype and device of the validated ``like``."""
    operator = Operator(matrix)
    operator.dtype, operator.device = like.dtype, like.device
    return operator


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
        self.operator = _trusted_operator(self.matrix, operator)
        self.kind = operator.kind
        self.with_matrix = with_matrix
        if self.kind == "sparse":
            self.transposed = _transposed_csr(self.matrix)
        elif self.kind == "dense":
            self.transposed = self.matrix.mH.resolve_conj().contiguous()
        else:
            self.transposed = _TransposedOperator(operator)
        self.transposed_operator = _trusted_operator(self.transposed, operator)
        if with_matrix:
            self.grad = torch.zeros_like(self.matrix.values() if self.kind == "sparse" else self.matrix)

    @functools.cached_property
    def rate(self):
        """ρ = max(‖Ã‖₁, ‖Ãᵀ‖₁), Ã = A − μI with the shift μ = tr(A) / n that cancels in λ yᵀ."""
        n = self.operator.n
        if not n:
            return 0.0
        shift = self.operator.trace().item() / n  # complex for a complex A
        return max(float(Operator(M).shifted_norm1(shift)) for M in (self.matrix, self.transposed))

    def add_product(self, left, right, alpha=1.0):
        """∂A += alpha · left · rightᴴ (on the pattern for a sparse A); left, right: (n, K)."""
        if self.kind == "sparse":
            # A sampled dense-dense product: only the stored entries are formed.
            self.grad += torch.sparse.sampled_addmm(self.matrix, left, right.mH, beta=0.0, alpha=alpha).values()
        else:
            self.grad.addmm_(left, right.mH, alpha=alpha)


class _SolvedPath:
    """exp(sign·s·M) X₀ for s on a span by the forward's solver, started at the nearest known state.

    For methods without a trajectory. ``anchors`` are (s, state (n, k)) pairs, sorted
    by s; the latest value of every read becomes an anchor, so reads that move along
    the span (as the adjoint's do) never integrate the same stretch twice.
    """

    def __init__(self, solve, operator, sign, anchors):
        self.solve = solve
        self.operator = operator
        self.sign = sign
        self.anchors = list(anchors)

    def values(self, times, weights=None):
        """(n, k, len(times)) values at |t| = ``times``, scaled by ``weights`` if given."""
        starts = [s for s, _ in self.anchors]
        owner = [max(0, bisect.bisect_right(starts, s) - 1) for s in times]
        out = None
        for number in sorted(set(owner)):
            rows = sorted((i for i, o in enumerate(owner) if o == number), key=lambda i: times[i])
            start, state = self.anchors[number]
            solved = self.solve(self.operator, state, [self.sign * (times[i] - start) for i in rows])
            if out is None:
                out = solved.new_empty(tuple(state.shape) + (len(times),))
            scale = [1.0 if weights is None else weights[i] for i in rows]
            out[:, :, rows] = solved.permute(1, 2, 0) * solved.new_tensor(scale)
            if times[rows[-1]] > start:
                latest = times[rows[-1]]
                self.anchors.insert(bisect.bisect_right([s for s, _ in self.anchors], latest), (latest, solved[-1]))
        return out


class _Setting:
    """What the Function needs besides tensors: the validated problem, the solver call and
    the choice of adjoint."""

    def __init__(self, problem, solver, tol, options, adjoint="auto"):
        self.problem = problem
        self.solver = solver
        self.tol = tol
        self.options = options
        self.adjoint = adjoint
        self.info = None
        self.trajectory = None

    def chebyshev_plan(self, adjoint, injected):
        """The :class:`~.chebyshev.ChebyshevPlan` of the backward, or None for the solver's adjoint.

        ``"auto"`` takes the Chebyshev adjoint for a stored A when its degree d is at
        most ``chebyshev.DEGREE_MAX`` and, after a Krylov forward of m products with P
        nonzero output gradients, d ≤ m + 7·P: the Krylov adjoint costs one λ solve over
        the sweep plus about 12 products and their ∂A integrals per further output, the
        Chebyshev adjoint 2d products without orthogonalisation. Calibrated on D_v
        (bench_autograd's problem): the two break even at P ≈ 3 for 10242 vertices
        (d = 47, m = 26) and P ≈ 8 for 163842 (d = 136, m = 77).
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

    def forward(self):
        """The forward solve; a Krylov forward also keeps its :class:`~.krylov.Trajectory`."""
        if self.solver is expm_multiply_krylov:
            self.trajectory = Trajectory()
            result, self.info = self.solver(self.problem, self.tol, observer=self.trajectory, **self.options)
        else:
            result, self.info = self.solver(self.problem, self.tol, **self.options)
        return result

    def solve(self, operator, X, times, observer=None):
        """exp(t_i A) X for the grid ``times`` with the forward's solver: (len(times), rows, k).

        ``operator`` is an :class:`Operator` and X an (n, k) block the forward already
        validated, so nothing is checked again. ``observer``: see ``expm_multiply_krylov``.
        """
        options = self.options if observer is None else dict(self.options, observer=observer)
        return self.solver(trusted_problem(operator, X, times), self.tol, **options)[0]

    def integral(self, adjoint, sweep, B, Y):
        """The ∂A accumulator of a sweep: exact on Krylov trajectories, by quadrature otherwise."""
        if self.trajectory is not None:
            return _KrylovIntegral(adjoint, self.trajectory, sweep.sign, self.tol)
        anchors = [(0.0, B)] + [(time, Y[index]) for time, index in zip(sweep.times, sweep.indices)]
        y_path = _SolvedPath(self.solve, adjoint.operator, sweep.sign, anchors)
        return _NodeQuadrature(adjoint, y_path, sweep.sign, self.tol, max(len(self.problem.times), 1))

    def propagate(self, adjoint, integral, lam, sign, anchor, intervals):
        """λ at the bottom of ``intervals`` (grid intervals (low, high), descending from
        ``anchor``) from λ(anchor) = ``lam``, adding ∫ λ yᵀ over them to ∂A.

        A Krylov solve integrates each of its steps while the basis is in place; other
        methods read λ at the quadrature nodes off a :class:`_SolvedPath`.
        """
        span = anchor - intervals[-1][0]
        operator = adjoint.transposed_operator
        if self.trajectory is not None:
            observer = None if integral is None else _LambdaSteps(integral, anchor)
            lam = self.solve(operator, lam, [sign * span], observer)[-1]
            if integral is not None:
                integral.passed(intervals[-1][0])
            return lam
        path = _SolvedPath(self.solve, operator, sign, [(0.0, lam)])
        if integral is not None:
            integral.add(path, anchor, intervals)
        return path.values([span])[..., 0]

    def sweep(self, adjoint, sweep, G, Y, B, injected):
        """λ(0) of one sweep (n, k); adds the sweep's share of ∂A to ``adjoint.grad``.

        ``injected[i]`` tells whether G_i ≠ 0: λ is zero beyond the last injection, and
        one solve carries it from an injection down to the next one (or to 0).
        """
        starts = [0.0] + sweep.times[:-1]
        here = [i for i, index in enumerate(sweep.indices) if injected[index]]
        if not here:
            return torch.zeros_like(B)
        integral = self.integral(adjoint, sweep, B, Y) if adjoint.with_matrix else None
        lam = None
        for i, below in zip(reversed(here), list(reversed(here))[1:] + [-1]):
            lam = G[sweep.indices[i]] if lam is None else lam + G[sweep.indices[i]]
            intervals = [(starts[j], sweep.times[j]) for j in range(i, below, -1)]
            lam = self.propagate(adjoint, integral, lam, sweep.sign, sweep.times[i], intervals)
        if integral is not None:
            integral.finish()
        return lam


# Basis blocks per sampled product when a forward step's ∂A is formed.
_FLUSH_BLOCKS = 24


class _KrylovIntegral:
    """s ∫ λ(σ) y(σ)ᵀ dσ of one sweep, exactly on the Krylov steps of y and λ.

    On a piece [a, b] inside one forward step (basis V, y(σ) = Σ_i c_i(σ) V_i) and one
    λ step (basis W, λ(σ) = Σ_l d_l(σ) W_l) both coefficient vectors follow linear
    recurrences, c(σ) = exp(s(σ − a)H) c(a) and d(σ) = exp(s(b − σ)H_λ) d(b), so

        M = ∫_a^b d(σ) c(σ)ᵀ dσ = top-right block of exp((b − a) [[s H_λ, d(b) c(a)ᵀ], [0, s Hᵀ]])

    (Van Loan), one small exponential and no quadrature. Λ_i += Σ_l M_li W_l is added
    while W is in place (see :class:`_LambdaSteps` and :class:`_StepAccumulator`); when
    the walk has passed below a forward step, ∂A += s Σ_i Λ_i V_iᵀ on the pattern in one
    sampled product per ``_FLUSH_BLOCKS`` blocks, after transposing those blocks of V and
    Λ into the operand layout. Memory: one Λ (the size of a forward basis) and
    ``_StepAccumulator.ROWS`` waiting blocks per forward step that the current λ step
    overlaps, and the transposed blocks.
    """

    def __init__(self, adjoint, trajectory, sign, tol):
        self.adjoint = adjoint
        self.trajectory = trajectory
        self.sign = sign
        self.drop = 1e-2 * tol
        self.accumulated = {}

    def add_lambda_step(self, anchor, start, length, beta, H, W):
        """Integrate the λ step u ∈ [start, start + length] (σ = anchor − u), basis W (m, n, k)."""
        sign = self.sign
        low, high = anchor - start - length, anchor - start
        for number, a, b in self.trajectory.pieces(sign, low, high):
            forward = self.trajectory.steps[sign][number]
            c = forward.coefficients(sign, a - forward.start)
            d = torch.linalg.matrix_exp(sign * (anchor - b - start) * H)[:, 0] * beta
            size, lam_size = len(c), len(d)
            block = c.new_zeros((lam_size + size, lam_size + size))
            block[:lam_size, :lam_size] = sign * H
            block[:lam_size, lam_size:] = torch.outer(d, c.conj())
            block[lam_size:, lam_size:] = sign * forward.H.mH
            integral = torch.linalg.matrix_exp((b - a) * block)[:lam_size, lam_size:]
            if number not in self.accumulated:
                self.accumulated[number] = _StepAccumulator(W, size)
            self.accumulated[number].add(W, integral, self.drop)

    def passed(self, low):
        """The walk is below σ = ``low``: finish the forward steps above it.

        Called after a λ solve has returned its basis to the pool, which the transpose
        of V then reuses.
        """
        self._flush(lambda step: step.start >= low)

    def _flush(self, done):
        """∂A += s Σ_i Λ_i V_iᵀ for the forward steps that are ``done``."""
        steps = self.trajectory.steps[self.sign]
        for number in sorted(self.accumulated, reverse=True):
            if not done(steps[number]):
                continue
            _, V = self.trajectory.basis(self.sign, number)
            size, n, k = V.shape
            accumulator = self.accumulated.pop(number)
            accumulated = accumulator.value().mul_(self.sign)
            # V and Λ go into the sampled product _FLUSH_BLOCKS blocks at a time, so the
            # transposed copies stay small.
            scratch = workspace.take(2 * min(size, _FLUSH_BLOCKS) * n * k, V.dtype, V.device)
            for first in range(0, size, _FLUSH_BLOCKS):
                count = min(_FLUSH_BLOCKS, size - first)
                left = scratch[: count * n * k].view(n * k, count).copy_(accumulated[:, first:first + count])
                right = scratch[count * n * k: 2 * count * n * k].view(n * k, count)
                right.copy_(V[first:first + count].reshape(count, n * k).T)
                self.adjoint.add_product(left.view(n, k * count), right.view(n, k * count))
            accumulator.release()
            workspace.give(scratch)

    def finish(self):
        self._flush(lambda step: True)


class _StepAccumulator:
    """Λ = Σ Wᵀ M of one forward step, (n·k, m): the layout of the sampled product's operand.

    Each piece's M (m_λ × m) is cut to its significant columns (early in the forward
    step y needs only its leading blocks: c_i(σ) decays like (σ‖A‖)^i / i!) and to its
    numerical rank ρ (an SVD, singular values below ``drop`` of the largest left out),
    and its rows (U S)ᵀ W wait in a buffer of ``ROWS`` blocks: one GEMM then adds many
    pieces to Λ, instead of one pass over Λ per piece.
    """

    ROWS = 32

    def __init__(self, like, size):
        self.blocks = like[0].numel()
        self.size = size
        self.dtype, self.device = like.dtype, like.device
        self.buffer = workspace.take(self.blocks * size, self.dtype, self.device)
        self.accumulated = self.buffer[: self.blocks * size].view(self.blocks, size).zero_()
        self.rows_buffer = None
        self.factors = []
        self.count = 0

    def add(self, W, integral, drop):
        """Λ += Wᵀ M for a λ basis W (m_λ, n, k) and M = ``integral`` (m_λ × m, float64)."""
        magnitude = integral.abs().amax(0)
        if not bool(magnitude.max() > 0):
            return
        used = int((magnitude > drop * magnitude.max()).nonzero().max()) + 1
        U, S, Vh = torch.linalg.svd(integral[:, :used], full_matrices=False)
        rank = int((S > drop * S[0]).sum())
        flat = W.reshape(len(W), -1)
        if rank > self.ROWS:
            self.accumulated[:, :used].addmm_(flat.T, integral[:, :used].to(self.dtype))
            return
        if self.count + rank > self.ROWS:
            self._settle()
        if self.rows_buffer is None:
            self.rows_buffer = workspace.take(self.ROWS * self.blocks, self.dtype, self.device)
        rows = self.rows_buffer[: self.ROWS * self.blocks].view(self.ROWS, self.blocks)
        torch.mm((U[:, :rank] * S[:rank]).T.to(self.dtype), flat, out=rows[self.count:self.count + rank])
        factor = integral.new_zeros((rank, self.size))
        factor[:, :used] = Vh[:rank]
        self.factors.append(factor)
        self.count += rank

    def _settle(self):
        if self.count:
            rows = self.rows_buffer[: self.ROWS * self.blocks].view(self.ROWS, self.blocks)[: self.count]
            self.accumulated.addmm_(rows.T, torch.cat(self.factors).to(self.dtype))
        self.factors, self.count = [], 0

    def value(self):
        """Λ with every waiting piece added."""
        self._settle()
        return self.accumulated

    def release(self):
        workspace.give(self.buffer)
        if self.rows_buffer is not None:
            workspace.give(self.rows_buffer)


class _LambdaSteps:
    """The observer of a λ solve: hands every accepted step to the integral, keeps nothing."""

    def __init__(self, integral, anchor):
        self.integral = integral
        self.anchor = anchor

    def step(self, sign, arnoldi, start, length, beta, X, window):
        m = arnoldi.size
        self.integral.add_lambda_step(self.anchor, start, length, beta, arnoldi.H[:m, :m], arnoldi.V[:m])

    def keeps(self, sign, arnoldi):
        return False


class _NodeQuadrature:
    """s ∫ λ(σ) y(σ)ᵀ dσ of one sweep by Gauss–Legendre nodes (see :func:`quadrature_rule`).

    For methods without a trajectory: y and λ are read at the nodes of consecutive
    intervals in chunks of about ``budget`` nodes, one sampled product per chunk.
    """

    def __init__(self, adjoint, y_path, sign, tol, budget):
        self.adjoint = adjoint
        self.y_path = y_path
        self.sign = sign
        self.tol = tol
        self.budget = budget
        self.chunk = []

    def add(self, lam_path, anchor, intervals):
        """Add the grid intervals (low, high), descending, where λ(σ) = lam_path at u = anchor − σ."""
        for low, high in intervals:
            nodes, weights = quadrature_rule(self.adjoint.rate * (high - low), self.tol)
            sigmas = (low + (high - low) * nodes).tolist()
            lam = lam_path.values([anchor - sigma for sigma in sigmas], (self.sign * (high - low) * weights).tolist())
            self.chunk.append((lam, sigmas))
            if sum(len(part) for _, part in self.chunk) >= self.budget:
                self.finish()

    def finish(self):
        if not self.chunk:
            return
        lam = torch.cat([block for block, _ in self.chunk], dim=2)
        y = self.y_path.values([sigma for _, part in self.chunk for sigma in part])
        n = lam.shape[0]
        self.adjoint.add_product(lam.reshape(n, -1), y.reshape(n, -1))
        self.chunk = []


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
            # Re⟨G_i, A Y_i⟩: t is real (torch's convention for a real input of a complex map).
            grad_t = torch.stack([(G[i].conj() * operator.matmul(Y[i])).real.sum() for i in range(len(problem.times))])
        if need_matrix or need_B:
            adjoint = _Adjoint(operator, need_matrix)
            injected = G.reshape(len(G), -1).ne(0).any(1).tolist()
            plan = setting.chebyshev_plan(adjoint, injected) if any(injected) else None
            setting.info.adjoint = "solver" if plan is None else f"chebyshev (degree {plan.degree})"
            if plan is not None:
                if setting.trajectory is not None:
                    setting.trajectory.release()
                indices = [i for i, nonzero in enumerate(injected) if nonzero]
                sources = G if len(indices) == len(G) else G[indices]
                grad_B = chebyshev.chebyshev_adjoint(adjoint, plan, B, sources, [problem.times[i] for i in indices])
            else:
                grad_B = torch.zeros_like(B)
                for i in problem.zero_indices:
                    grad_B += G[i]
                for sweep in problem.sweeps:
                    grad_B += setting.sweep(adjoint, sweep, G, Y, B, injected)
            if setting.trajectory is not None:
                setting.trajectory.release()
            if need_matrix:
                grad_matrix = adjoint.grad
        return None, grad_matrix, grad_B if need_B else None, grad_t


def requires_grad(problem, t):
    """Whether autograd must see this call: grad mode is on and A, B or t requires grad."""
    A = problem.operator.A
    tensors = [problem.B, t] + ([A] if isinstance(A, torch.Tensor) else [])
    return torch.is_grad_enabled() and any(isinstance(x, torch.Tensor) and x.requires_grad for x in tensors)


def differentiable_solve(solver, problem, t, tol, options, adjoint="auto"):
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
    setting = _Setting(problem, solver, tol, options, adjoint)
    result = _ExpmMultiply.apply(setting, matrix, problem.B, times)
    return result, setting.info
