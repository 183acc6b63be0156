r"""Krylov (global Arnoldi) time stepping for X(t) = exp(tA) B with dense output.

The k columns of B (n × k) share one basis of n × k blocks V_1 = B / β, V_2, …
(global Arnoldi, weighted inner product ⟨X, Y⟩_w = Σ_c w_c ⟨X_c, Y_c⟩, β = ‖B‖_w):

    A [V_1 … V_m] = [V_1 … V_m] (H_m ⊗ I_k) + h_{m+1,m} V_{m+1} (e_mᵀ ⊗ I_k),
    exp(sA) B ≈ β Σ_i [exp(s H_m) e_1]_i V_i   for every s of a step [0, h],

with the error estimate err(h) = β |[exp(h Ĥ)]_{m+1,1}|, Ĥ = [[H_m, 0], [h_{m+1,m} e_mᵀ, 0]]
((m+1) × (m+1)): one small exponential gives the coefficients and the estimate. The
basis grows until a step to the end of the sweep meets tol (up to ``m_max``, or what
``max_memory`` allows), then the step size adapts on that basis. Orthogonalisation is
incomplete (a short recurrence) or full (CGS2), ``orth="auto"`` choosing; the basis
lives in the pooled buffer of :mod:`.workspace`, or at first in the output rows it will
fill (:func:`_output_rows_for_basis`). Design notes: docs/EXPM.md.
"""
import functools
import itertools
import math

import torch

from . import workspace
from .info import ExpmInfo
from .matrix_exponential import matrix_exp, matrix_exp_column
from .memory import basis_size
from .norms import column_norms, real_view

ORTHOGONALIZATIONS = ("auto", "full", "incomplete")

# Step-size search on a fixed basis: safety factor and the bounds of one shrink.
_SAFETY = 0.9
_MIN_SHRINK = 0.05
# An accepted step whose error is below this share of its allowance is retried longer
# once, aiming at this share.
_FAR_BELOW = 0.1
_RETRY_TARGET = 0.5
# Error / allowance below which the basis is checked after every block (see _Stepper._step).
_CLOSE = 1e3
# Outputs of a step combined by basis segments (see _Stepper._combine_by_segments): the
# outputs and basis rows of a column tile fit in this many bytes, a few times the L2 cache
# and within a shared L3; a segment's pass over its outputs costs about this many blocks.
_SEGMENTED_BYTES = 16 * 2**20
_SEGMENT_COST = 2
# Gram–Schmidt against at most this many basis blocks: a dot product per block (complex
# blocks always; real ones of at least _LONG_DOTS entries, see dots()).
_FEW_DOTS = 4
_LONG_DOTS = 2**18
# Unweighted float64 blocks of at least this many entries: the norm as √(x·x) (see Arnoldi.norm).
_LONG_NORM = 2**15
_EPS64 = torch.finfo(torch.float64).eps
#: Σ|β y_i| beyond this many times the columns' norms means the incomplete basis cancels: an
#: orthonormal one of m ≤ 128 blocks gives at most √m ≈ 11 times.
CANCELLATION = 100.0
# orth="auto" with n up to this: full orthogonalisation, basis up to n (exact after n blocks).
FULL_BELOW = 128
# A sweep's first basis in its output rows (see _output_rows_for_basis): at least this many
# rows and this many entries per block; whether it will fit is foreseen after _FORESEE_AT blocks.
_OUTPUT_BASIS_ROWS = 12
_OUTPUT_BASIS_ENTRIES = 2**16
_FORESEE_AT = 8


class Arnoldi:
    """Global Arnoldi recurrence: one basis of (n, k) blocks shared by the k columns.

    Parameters
    ----------
    operator : Operator
    m_max : int
        Largest basis size; the buffer holds m_max + 1 blocks.
    k : int
        Number of columns.
    buffer : 1-D tensor of at least (m_max + 1)·n·k elements, optional
        Storage for the basis (see :mod:`.workspace`); a new one by default.
    unit : float
        A power of two u (:attr:`~.problem.Problem.time_unit`): the blocks are formed as
        (uA)V_j, whose norms stay in the float range where those of A V_j would not
        (‖A‖ = 1e200 with t = 1e-200); H is kept in A's units (divided by u, exactly).

    The breakdown threshold is relative to the largest Hessenberg entry seen so far, a
    lower estimate of ‖A‖ that costs no pass over A.
    """

    def __init__(self, operator, m_max, k, buffer=None, unit=1.0):
        self.operator = operator
        self.unit = unit
        self.dtype = operator.dtype
        self.m_max, self.n, self.k = m_max, operator.n, k
        shape = (m_max + 1, operator.n, k)
        if buffer is None:
            buffer = torch.empty(shape[0] * shape[1] * shape[2], dtype=self.dtype, device=operator.device)
        self.buffer = buffer
        self.V = buffer[: shape[0] * shape[1] * shape[2]].view(shape)
        self.H = torch.zeros((m_max + 1, m_max), dtype=hessenberg_dtype(self.dtype), device=operator.device)
        self.scale_seen = torch.zeros((), dtype=torch.float64, device=operator.device)
        self.breakdown_factor = 100 * torch.finfo(self.dtype).eps

    def like(self, buffer, m_max=None):
        """A new recurrence of this kind on the same operator and sizes (or ``m_max``), in ``buffer``."""
        return Arnoldi(self.operator, self.m_max if m_max is None else m_max, self.k, buffer, self.unit)

    def moved(self, m_max, buffer):
        """This recurrence as it stands, its blocks copied into ``buffer``, with room for ``m_max``.

        For a basis that outgrows the output rows it was started in (see
        :func:`_output_rows_for_basis`): the recurrence goes on where it was.
        """
        other = self.like(buffer, m_max)
        other.V[: self.size + 1].copy_(self.V[: self.size + 1])
        other._continue_from(self)
        return other

    def _continue_from(self, other):
        """Take over the state of ``other`` (same operator and k) after its blocks were copied in."""
        j = other.size
        self.H[: j + 1, :j] = other.H[: j + 1, :j]
        for name in ("start_weights", "weights", "root_weights", "size", "broken", "scale_seen"):
            setattr(self, name, getattr(other, name))

    def start(self, X, weights):
        """Reset the basis to V_1 = X / β, β = ‖X‖_w; returns β (0-d float64).

        ``weights`` (k,) float64 define the inner product ⟨X, Y⟩_w = Σ_c w_c ⟨X_c, Y_c⟩;
        None is the plain Frobenius product (every weight 1), which saves a pass per block.
        """
        self.start_weights = weights
        self.weights = None if weights is None else weights.to(self.dtype)
        self.root_weights = None if weights is None else weights.sqrt()
        beta = self.norm(X)
        largest = None
        # X / s for a real s, on the real view: torch's complex division by a subnormal
        # (or huge) real number is NaN, as it squares the divisor.
        def divided(s, out=None):
            quotient = torch.div(real_view(X), s, out=None if out is None else real_view(out))
            return out if out is not None else torch.view_as_complex(quotient) if X.is_complex() else quotient

        if not bool(torch.isfinite(beta) & (beta > 0)) and bool(X.ne(0).any()):
            # The squares under- or overflowed (torch's norms do not rescale): ‖X‖ = s‖X / s‖.
            largest = real_view(X).abs().max()
            beta = self.norm(divided(largest)) * largest.to(torch.float64)
        limits = torch.finfo(self.dtype)
        if bool(beta > 0) and not 1 / limits.max <= float(beta) <= 1 / limits.tiny:
            # 1/β would overflow or underflow the working dtype (a B of subnormal or huge
            # entries): X / max|X| first, then by β / max|X|, which lies in [1, √(nk)].
            largest = real_view(X).abs().max() if largest is None else largest
            divided(largest, out=self.V[0])
            real_view(self.V[0]).div_((beta / largest.to(torch.float64)).to(largest.dtype))
        else:
            inverse = torch.where(beta > 0, 1 / beta.clamp_min(torch.finfo(torch.float64).tiny), 0.0)
            torch.mul(X, inverse.to(self.dtype), out=self.V[0])
        self.H.zero_()
        self.size = 0
        self.broken = beta == 0
        return beta

    def norm(self, X):
        """‖X‖_w (0-d float64) for X of shape (n, k).

        Unweighted float64 blocks of ``_LONG_NORM`` entries or more: √ of a BLAS dot product,
        which runs on all threads where ``vector_norm`` runs on one (7.9M entries: 2.2
        against 3.9 ms; 0.49M: 0.10 against 0.15 ms). Neither rescales, so both leave the
        float range alike; float32 keeps ``vector_norm``'s more accurate summation.
        """
        if self.weights is None:
            real = real_view(X)
            if real.dtype == torch.float64 and real.numel() >= _LONG_NORM and real.is_contiguous():
                flat = real.view(-1)
                return torch.dot(flat, flat).sqrt()
            return torch.linalg.vector_norm(real).to(torch.float64)
        return torch.linalg.vector_norm(column_norms(X) * self.root_weights)

    def _dual(self, w):
        """The flat vector whose plain dot product with a flat block is ⟨block, w⟩_w."""
        return (w if self.weights is None else w * self.weights).view(-1)

    def extend(self, window):
        """Add one block to the basis.

        ``window=None`` orthogonalises against the whole basis with classical Gram–Schmidt
        run twice (CGS2: the second pass restores what cancellation lost in the first);
        an integer orthogonalises once against the last ``window`` blocks only. With the
        whole space spanned (n blocks, full orthogonalisation) the step is exact: the
        remainder is rounding and counts as a breakdown.
        """
        j = self.size
        n, k = self.V.shape[1:]
        w = self.operator.matmul_into(self.V[j], self.V[j + 1])
        if self.unit != 1.0:
            w.mul_(self.unit)
        first = 0 if window is None else max(0, j + 1 - window)
        basis = self.V[first:j + 1].view(j + 1 - first, n * k)
        flat = w.view(n * k)
        coefficients = dots(basis, self._dual(w))
        flat.addmv_(basis.T, coefficients, alpha=-1)
        if window is None:
            correction = dots(basis, self._dual(w))
            flat.addmv_(basis.T, correction, alpha=-1)
            coefficients = coefficients + correction
        coefficients = coefficients.to(self.H.dtype)
        norm = self.norm(w)
        self.scale_seen = torch.maximum(self.scale_seen, torch.maximum(coefficients.abs().max(), norm))
        self.broken = self.broken | (norm <= self.breakdown_factor * self.scale_seen)
        if window is None and j + 1 == n:
            self.broken = torch.ones_like(self.broken)
        norm = torch.where(self.broken, 0.0, norm)
        # scale_seen and the breakdown test stay in the units of uA, H is in A's.
        self.H[first:j + 1, j] = coefficients if self.unit == 1.0 else coefficients / self.unit
        self.H[j + 1, j] = norm if self.unit == 1.0 else norm / self.unit
        inverse = torch.where(self.broken, 0.0, 1 / norm.clamp_min(torch.finfo(torch.float64).tiny))
        w.mul_(inverse.to(self.dtype))
        self.size = j + 1

    def exponentials(self, sign, steps):
        """exp(sign·s·Ĥ)[:, 0] for every s in ``steps`` (increasing): (len(steps), size + 1) float64.

        Entries [..., :size] are the coefficients y(s) = exp(s H) e_1, entry [..., size]
        is h_{m+1,m} e_mᵀ ∫_0^s exp(u H) e_1 du (see the module docstring). Successive
        offsets are chained, exp(s_{i+1}Ĥ) e_1 = exp((s_{i+1} − s_i)Ĥ) exp(s_i Ĥ) e_1, with
        one exponential per distinct increment: an equispaced grid then takes one or a few
        exponentials of a short step (few squarings) instead of one per offset (at m = 128,
        15 offsets: 260 ms). The rounding of the chain adds up to that of one exponential
        of the whole step, ε‖sĤ‖.
        """
        m = self.size
        augmented = self.H.new_zeros((m + 1, m + 1))
        augmented[:m, :m] = self.H[:m, :m]
        augmented[m, m - 1] = self.H[m, m - 1]
        increments = [b - a for a, b in zip([0.0] + list(steps[:-1]), steps)]
        distinct = sorted(set(increments))
        scales = torch.tensor(distinct, dtype=torch.float64, device=self.H.device) * sign
        if len(steps) == 1:
            return matrix_exp_column(scales[:, None, None] * augmented)
        propagators = matrix_exp(scales[:, None, None] * augmented)
        which = [distinct.index(increment) for increment in increments]
        columns = [propagators[which[0], :, 0]]
        for index in which[1:]:
            columns.append(propagators[index] @ columns[-1])
        return torch.stack(columns)

    def error_entry(self, sign, step):
        """|[exp(sign·step·Ĥ) e_1]_{m+1}| (0-d): the entry the error estimate reads."""
        return self.exponentials(sign, [step])[0, -1].abs()

    def hessenberg_norm(self):
        """‖H_m‖₁ (0-d), a lower estimate of ‖A‖₁ on the Krylov space."""
        return self.H[: self.size + 1, : self.size].abs().sum(0).max()

    def combine(self, coefficients, out=None):
        """Σ_i y_i V_i for Y of shape (q, m ≤ size): (q, n, k) in the working dtype."""
        q, m = coefficients.shape
        n, k = self.V.shape[1:]
        basis = self.V[:m].view(m, n * k)
        if out is None:
            return (coefficients.to(self.dtype) @ basis).view(q, n, k)
        torch.mm(coefficients.to(self.dtype), basis, out=out.view(q, n * k))
        return out


def dots(basis, w):
    """The Hermitian products ⟨V_i, w⟩ = V_iᴴ w of the rows of ``basis`` (j, N) with w (N,).

    As conj(V w̄): conjugating the one vector w, not the j rows (a product with
    ``basis.conj()`` copies the whole conjugated basis first: 84 ms instead of 10 ms for
    64 rows of 65536); up to ``_FEW_DOTS`` rows one ``torch.vdot`` each, which needs no
    conjugated copy at all (2 rows of 65536: 0.15 ms against 0.34 ms). Real rows: one
    matrix-vector product, or up to ``_FEW_DOTS`` rows of ``_LONG_DOTS`` entries or more one
    ``torch.dot`` each (the short recurrence at millions of entries: 2 rows of 7.9M, 5.4
    against 7.8 ms; 0.49M, 0.19 against 0.24 ms; shorter rows pay the extra calls).
    """
    few = len(basis) <= _FEW_DOTS
    if not w.is_complex():
        if few and basis.shape[1] >= _LONG_DOTS:
            return torch.stack([torch.dot(row, w) for row in basis])
        return basis @ w
    if few:
        # The short recurrence's few rows: torch.vdot reads the conjugate in place.
        return torch.stack([torch.vdot(row, w) for row in basis])
    return torch.mv(basis, w.conj().resolve_conj()).conj()


def _segments(bounds, segment_cost):
    """Split outputs 0 … q−1 with nondecreasing block counts ``bounds`` into runs sharing basis segments.

    Returns [(c_j, U_{j−1}, U_j)]: segment j adds blocks [U_{j−1}, U_j) to outputs c_j … q−1
    (c_0 = 0, U_{−1} = 0, U_j = bounds[c_{j+1} − 1], the last U = bounds[-1]). Its cost is
    (q − c_j)·(U_j − U_{j−1} + ``segment_cost``): the products' work plus a pass over the
    outputs. The split minimises the sum (a shortest path over the outputs where the count
    grows); with ``segment_cost`` 0 every growth starts a segment.
    """
    q = len(bounds)
    starts = [0] + [i for i in range(1, q) if bounds[i] > bounds[i - 1]]
    if segment_cost == 0:
        cuts = starts
    else:
        # best[b]: cheapest cover of the outputs before starts[b] (b = len(starts): all).
        ends = starts[1:] + [q]
        best, previous = [0.0] + [math.inf] * len(starts), [0] * (len(starts) + 1)
        for b in range(1, len(starts) + 1):
            upper = bounds[ends[b - 1] - 1]
            for a in range(b):
                lower = bounds[starts[a] - 1] if starts[a] else 0
                cost = best[a] + (q - starts[a]) * (upper - lower + segment_cost)
                if cost < best[b]:
                    best[b], previous[b] = cost, a
        cuts, b = [], len(starts)
        while b > 0:
            b = previous[b]
            cuts.append(starts[b])
        cuts.reverse()
    uppers = [bounds[c - 1] for c in cuts[1:]] + [bounds[-1]]
    lowers = [0] + uppers[:-1]
    return list(zip(cuts, lowers, uppers))


def _output_rows_for_basis(problem, result, sweep, size):
    """The rows of ``result`` that hold the outputs of ``sweep``, flat, as the buffer of its first basis; or None.

    A step's outputs are combined from its basis only once the basis is complete, so until
    then the rows they will fill can hold the basis (block i in the sweep's i-th output row,
    the step's combine reading each column tile of the basis before writing it): no buffer of
    its own, whose first touch on the CPU is a page fault per 4 KiB (at |V| = 163842 with 30
    samples, 110 MB: 0.17 against 0.20 s for a first call). That takes outputs that are
    consecutive rows in time order and of the working dtype, a grid of ``_OUTPUT_BASIS_ROWS``
    times or more, blocks of ``_OUTPUT_BASIS_ENTRIES`` entries or more (below that, buffers
    come from the allocator's own reused memory), and no pooled buffer that would serve (a
    later call on a warm pool pays no fault). The caller leaves out bases that the memory
    budget shortened (their steps are many and long: at 2.6M vertices 3 of 36 blocks). A
    basis that outgrows the rows, or is foreseen to (see ``_Stepper._foresee``), moves
    into a buffer of its own; after a step that does not end the sweep the rows hold
    outputs, and later steps take such a buffer.
    """
    n, k = problem.B.shape
    rows = sweep.indices
    if result.dtype != problem.operator.dtype or not result.is_contiguous():
        return None
    if len(rows) < _OUTPUT_BASIS_ROWS or n * k < _OUTPUT_BASIS_ENTRIES or rows != list(range(rows[0], rows[0] + len(rows))):
        return None
    if workspace.largest_pooled_bytes(result.dtype, result.device) >= (size + 1) * n * k * result.element_size():
        return None
    return result.view(-1)[rows[0] * n * k : (rows[-1] + 1) * n * k]


def hessenberg_dtype(dtype):
    """float64, or complex128 for complex blocks: the small matrices' working precision."""
    return torch.complex128 if dtype.is_complex else torch.float64


def expm_multiply_krylov(
    problem, tol, *, m_max=None, max_memory="auto", orth="auto", orth_window=2, check_every=4, structure="general",
    observer=None,
):
    """exp(t_i A) B for every t_i of the grid by adaptive Krylov steps with dense output.

    Parameters
    ----------
    problem : Problem
        Validated inputs (see :func:`.problem.make_problem`).
    tol : float
        Relative tolerance (see :func:`~torchflow.expm.expm_multiply`).
    m_max : int, optional
        Largest Krylov basis per step. Default 128 with incomplete orthogonalisation
        (its cost grows like m) and 32 with full (cost ∝ m²); capped at n. The buffer
        is reserved for m_max + 1 blocks, but on the CPU only the blocks a step uses are
        ever touched (and resident): at |V| = 163842 a 30-time flowline grid over
        0.2 r_M takes one step of 44–77 blocks instead of two of ≤ 64, fewer products
        and, under autograd, no basis to rebuild in the backward.
    max_memory : int, float, "auto" or None
        Bytes the basis may take: m_max is lowered to the blocks of n × k that fit
        ((m_max + 1)·n·k elements), and the steps shorten to match (several short steps
        on a small basis instead of one long one, as in KIOPS), at the same tolerance
        and with the same error estimate. ``"auto"`` (default): ``memory.AUTO_FRACTION`` (0.11) of
        the memory available when the call starts (:func:`.memory.available_memory`), at least 8
        blocks; None: no limit. ``info.krylov_m_max`` and ``info.krylov_m_max_reason``
        say what was chosen and why.
    orth : {"auto", "full", "incomplete"}
        ``"full"``: CGS2 against the whole basis (Arnoldi). ``"incomplete"``: one pass
        against the last ``orth_window`` vectors (a Lanczos-like short recurrence, exact
        in the Arnoldi relation for any A; fastest when A is close to skew- or
        self-adjoint). ``"auto"`` (default): incomplete, switching to full for the rest
        of the sweep as soon as a step's rounding estimate (cancellation in V_m y)
        exceeds a tenth of the tolerance while the basis cancels (Σ|β y_i| over
        ``CANCELLATION`` times ‖X‖) — the safe choice for non-normal A; full from
        the start when n ≤ ``FULL_BELOW``, with m_max = n by default, so that one step
        spans the whole space and is exact.
    orth_window : int
        Vectors kept in the incomplete recurrence (2 is the three-term recurrence).
    check_every : int
        Basis blocks between convergence checks while the estimate does not fall and
        is more than 1000 times the target (each check is one small exponential and
        one host sync); closer than that, every block; once it falls, the stride is
        extrapolated from the fall (see ``_Stepper._blocks_to_next_check``).
    structure : {"general", "hermitian", "skew-hermitian"}
        What A is (:func:`~torchflow.expm.expm_multiply` decides it with ``structure="auto"``,
        :mod:`.structure`): "general" runs the Arnoldi recurrence above; "hermitian"
        (A = Aᴴ, e.g. real symmetric) and "skew-hermitian" (A = −Aᴴ, complex blocks) the
        Lanczos recurrence (:mod:`.lanczos`: no Gram–Schmidt against the basis, a real
        symmetric tridiagonal T whose one eigendecomposition serves every trial step and
        output time). ``orth`` then means: "incomplete", the plain three-term recurrence;
        "full", reorthogonalised against the whole basis; "auto", as for Arnoldi; and
        the m_max defaults are the same. ``info.recurrence`` says which ran.
    observer : object, optional
        For the adjoint: ``observer.step(sign, arnoldi, start, step, beta, X, window)``
        after every accepted step (see :meth:`_Stepper.run`), and
        ``observer.keeps(sign, arnoldi)`` after every sweep, True if it keeps that
        basis (then not returned to the pool). :class:`~.trajectory.Trajectory` is one.

    Returns
    -------
    result : (len(t), n, k) tensor
    info : ExpmInfo
    """
    if orth not in ORTHOGONALIZATIONS:
        raise ValueError(f"orth must be one of {ORTHOGONALIZATIONS}, got {orth!r}")
    if int(orth_window) < 1:
        raise ValueError(f"orth_window must be a positive integer, got {orth_window}")
    if int(check_every) < 1:
        raise ValueError(f"check_every must be a positive integer, got {check_every}")
    if structure not in ("general", "hermitian", "skew-hermitian"):
        raise ValueError(f"structure must be 'general', 'hermitian' or 'skew-hermitian', got {structure!r}")
    operator = problem.operator
    n, k = problem.B.shape
    lanczos = structure != "general"
    if lanczos:
        from .lanczos import Lanczos  # lanczos imports this module

        recurrence = functools.partial(Lanczos, structure=structure, unit=problem.time_unit)
    else:
        recurrence = functools.partial(Arnoldi, unit=problem.time_unit)
    full = orth == "full" or (orth == "auto" and n <= FULL_BELOW)
    if m_max is None:
        m_max = n if n <= FULL_BELOW else 32 if full else 128
    if int(m_max) < 1:
        raise ValueError(f"m_max must be a positive integer, got {m_max}")
    result = problem.new_result()
    info = ExpmInfo("krylov", tol, orthogonalization="full" if full else "incomplete",
                    recurrence="lanczos" if lanczos else "arnoldi", structure=structure)
    estimates = torch.zeros(len(problem.times), dtype=torch.float64)
    if n and k and problem.sweeps:
        size, info.krylov_m_max_reason = basis_size(int(m_max), n, k, operator.dtype, operator.device, max_memory)
        info.krylov_m_max = size
        stepper = _Stepper(operator.dtype, tol, "full" if full else orth, int(orth_window), int(check_every), info)
        # replace: a pooled basis too small for this one is freed first (memory.basis_size counts it).
        stepper.size_limit = size
        stepper.take_buffer = functools.partial(
            workspace.take, (size + 1) * n * k, operator.dtype, operator.device, replace=True
        )
        try:
            for sweep in problem.sweeps:
                if stepper.arnoldi is None:
                    rows = None
                    if observer is None and size >= int(m_max):
                        rows = _output_rows_for_basis(problem, result, sweep, size)
                    if rows is not None:
                        stepper.arnoldi = recurrence(operator, min(size, len(rows) // (n * k) - 1), k, rows)
                        stepper.in_output = True
                        stepper.touch_output_blocks(0, _FORESEE_AT + 1)
                    else:
                        stepper.arnoldi = recurrence(operator, size, k, stepper.take_buffer())
                on_step = None if observer is None else functools.partial(observer.step, sweep.sign)
                stepper.run(sweep, problem.B, result, estimates, on_step=on_step)
                if stepper.in_output:
                    # The sweep's outputs now fill the rows its basis was built in.
                    info.basis_in_output = True
                    stepper.arnoldi, stepper.in_output = None, False
                elif observer is not None and observer.keeps(sweep.sign, stepper.arnoldi):
                    stepper.arnoldi = None
        finally:
            if stepper.arnoldi is not None and not stepper.in_output:
                workspace.give(stepper.arnoldi.buffer)
    info.matvecs = operator.matvecs
    info.error_estimates = estimates
    info.error_estimate = float(estimates.max()) if len(estimates) else 0.0
    return result, info


class _Stepper:
    """Time stepping along one sweep; holds the orthogonalisation mode, which ``auto`` may change.

    Error bookkeeping is per column: a bound e in the weighted norm of a step bounds
    column c by e · spread_c, spread_c = 1 / √w_c (see :meth:`_weights`).
    """

    def __init__(self, dtype, tol, orth, window, check_every, info):
        self.arnoldi = None  # set per sweep by the caller
        # Set by the caller: the basis size and a function that takes a buffer for it.
        self.size_limit, self.take_buffer = None, None
        # The basis is built in rows of the output (see _output_rows_for_basis).
        self.in_output = False
        self.tol = tol
        self.window = None if orth == "full" else window
        self.may_fall_back = orth == "auto"
        self.check_every = check_every
        self.info = info
        self.eps = torch.finfo(dtype).eps

    def run(self, sweep, B, result, estimates, on_step=None):
        """Advance X from X(0) = B through ``sweep.times`` and write every output.

        ``on_step(arnoldi, start, step, beta, X, window)``, if given, is called after
        every accepted step while its basis is in place: the step covers
        |t| ∈ [start, start + step], with X(start + s) ≈ β Σ_i [exp(sign·s·H) e_1]_i V_i
        built from the block X by ``window``.
        """
        arnoldi = self.arnoldi
        X = B
        length = sweep.times[-1]
        tau = 0.0
        position = 0
        reference = column_norms(X)
        accumulated = torch.zeros_like(reference)
        while position < len(sweep.times):
            norms = column_norms(X)
            if not bool(torch.isfinite(norms).all()):
                # The flow overflowed (a step's end is inf or NaN): no later step is finite
                # either, and its NaN step size would never advance. The outputs left say so.
                for p in range(position, len(sweep.times)):
                    result[sweep.indices[p]] = math.nan
                estimates[[sweep.indices[p] for p in range(position, len(sweep.times))]] = math.inf
                break
            reference = torch.maximum(reference, norms)
            self.spread = self._spread(reference, norms)
            remaining = length - tau
            step, local_error, beta = self._step(X, reference, remaining, length, sweep.sign)
            arnoldi = self.arnoldi  # _step may have moved the basis out of the output
            final = step == remaining
            count = position
            while count < len(sweep.times) and (final or sweep.times[count] - tau <= step):
                count += 1
            offsets = [sweep.times[p] - tau for p in range(position, count)]
            if not offsets or offsets[-1] != step:
                offsets.append(step)
            m = arnoldi.size
            coefficients = arnoldi.exponentials(sweep.sign, offsets)[:, :m] * beta  # (q, m)
            # Rounding: ε Σ|β y_i| from summing β Σ y_i V_i (unit blocks), which
            # cancellation in a non-orthogonal basis inflates, plus ε₆₄ h‖H‖₁ Σ|β y_i| from
            # the float64 exponential of h H.
            mass = coefficients.abs().sum(1).max()
            cancellation = self.eps * mass * self.spread
            # Full orthogonalisation helps only where the basis cancels (Σ|β y_i| far beyond
            # what orthonormal blocks give, √m ‖X‖); the rounding of an orthonormal
            # combination (float32 near its tolerance) stays whatever the basis.
            if self.may_fall_back and self.window is not None and bool(
                ((cancellation > 0.1 * self.tol * reference) & (mass * self.spread > CANCELLATION * reference)).any()
            ):
                self._fall_back()
                continue  # redo the step with full orthogonalisation
            outputs = [sweep.indices[p] for p in range(position, count)]
            if on_step is not None:
                on_step(arnoldi, tau, step, beta, X, self.window)
            X, dropped = self._combine(coefficients, reference, result, outputs)
            self.info.accepted_steps += 1
            self.info.krylov_sizes.append(m)
            # step·‖H‖₁ first: ε₆₄·step alone is subnormal for steps below 1e-292.
            rounding = cancellation + _EPS64 * (step * arnoldi.hessenberg_norm()) * mass * self.spread
            accumulated = accumulated + local_error + rounding + dropped
            reference = torch.maximum(reference, column_norms(X))
            estimates[outputs] = float((accumulated / torch.where(reference > 0, reference, 1.0)).max())
            position = count
            tau = length if final else tau + step
            if self.in_output and not final:
                # The next steps' bases would overwrite these outputs: a buffer of their own.
                arnoldi = self.arnoldi = arnoldi.like(self.take_buffer(), self.size_limit)
                self.in_output = False

    def _spread(self, reference, norms):
        """spread_c = 1 / √w_c (k,) of the step's inner product, 0 for a zero column.

        The weights w_c = (max ref / ref_c)² put every column on the scale of the
        largest, so one tolerance on the weighted norm meets the per-column relative
        tolerance. Columns within a factor 4 of the largest keep weight 1 (the plain
        product; a bound at most 4 times tighter than needed costs about one block);
        columns below ε of the largest are weighted as if at ε (their bound is then
        looser, and so reported). A column that is zero at the step's start stays zero
        in the shared basis and gets no weight.
        """
        largest = reference.max()
        if largest == 0:
            return torch.zeros_like(reference)
        spread = torch.clamp(reference, min=float(self.eps * largest)) / largest
        spread = torch.where(spread >= 0.25, 1.0, spread)
        return torch.where(norms > 0, spread, 0.0)

    def _combine(self, coefficients, reference, result, outputs):
        """Write β Σ_i y_i V_i of the output offsets into ``result[outputs]``.

        Returns the value at the last offset (the step's end, (n, k), in the working dtype)
        and the error (k,) of truncating y. Truncation: early offsets need few basis blocks
        (y_i(s) decays like (s‖A‖)^i / i!), so coefficients below 1e-2·tol·‖X‖_ref (the
        smallest column in weighted units) are dropped from the tail, and each output
        combines only the leading blocks it needs (:meth:`_combine_by_segments`); the
        dropped mass bounds the truncation error.
        """
        q, m = coefficients.shape
        live = self.spread > 0
        scale = (reference[live] / self.spread[live]).min() if bool(live.any()) else reference.new_ones(())
        significant = coefficients.abs() > 1e-2 * self.tol * scale
        positions = torch.arange(1, m + 1, device=coefficients.device)
        lengths = (significant * positions).max(1).values.clamp_min(1).tolist()
        kept = torch.zeros((q, m), dtype=torch.bool, device=coefficients.device)
        count = len(outputs)
        if count:
            end = None if q == count else (coefficients[-1], lengths[-1])
            value = self._combine_by_segments(coefficients[:count], lengths[:count], result, outputs, kept, end)
        else:
            kept[-1, : lengths[-1]] = True
            value = self.arnoldi.combine(coefficients[-1:, : lengths[-1]])[0]
        dropped = torch.where(kept, 0.0, coefficients.abs()).sum(1).max() * self.spread
        return value, dropped

    def _combine_by_segments(self, coefficients, lengths, result, outputs, kept, end=None):
        """The outputs of a step by basis segments, into ``result[outputs]``; returns the step's end (n, k).

        Output i needs the blocks below L_i (made nondecreasing). The outputs are split by
        :func:`_segments` into runs i ≥ c_j that share the blocks [U_{j−1}, U_j): one product
        adds that segment to all of them, so every block is read once per column tile and
        output i combines about its L_i blocks (against max L for all in one product:
        the Schrödinger example's 15 outputs of up to 128 blocks, n = 65536 complex, 33
        against 77 ms; D_v at |V| = 163842, 29 outputs of up to 44 blocks, 47–62 against
        71 ms a call with two threads, 65–74 against 124 with one). Where the outputs fit
        in ``_SEGMENTED_BYTES`` every length is its own segment and the outputs stay in the
        cache between segments; larger ones are combined
        in column tiles whose outputs and basis rows fit in that budget, with few
        segments (each costs a pass over its outputs' tile, ``_SEGMENT_COST`` blocks).
        Outputs that are not consecutive rows of ``result``, or of a narrower dtype (float32
        samples of a float64 solve, rounded once), go through a tile-sized buffer.

        ``end`` = (coefficients (m,), length): a step end that is no output, combined along
        segment by segment while the basis rows are in the cache (a product of its own would read
        the whole basis from memory again: 12 ms of 128 blocks on the Schrödinger example).
        The step's end is returned in the working dtype: that output's value, or ``end``'s.
        """
        count, m = coefficients.shape
        V = self.arnoldi.V
        n, k = V.shape[1:]
        width = n * k
        basis = V.view(-1, width)
        block = coefficients.to(V.dtype)
        bounds = list(itertools.accumulate(lengths, max))
        element = V.element_size()
        if count * width * element <= _SEGMENTED_BYTES:
            tile, segment_cost = width, 0
        else:
            tile, segment_cost = max(1024, _SEGMENTED_BYTES // ((count + bounds[-1]) * element)), _SEGMENT_COST
        segments = _segments(bounds, segment_cost)
        for first, lower, upper in segments:
            kept[first:count, lower:upper] = True
        flat_result = result.view(result.shape[0], -1)
        consecutive = outputs == list(range(outputs[0], outputs[0] + count))
        # A basis in the output rows is read tile by tile before that tile of the outputs is written.
        direct = result.dtype == V.dtype and consecutive and not self.in_output
        if direct:
            out = flat_result[outputs[0]:outputs[0] + count]
        else:
            buffer = torch.empty((count, min(tile, width)), dtype=V.dtype, device=V.device)
            rows = slice(outputs[0], outputs[0] + count) if consecutive else torch.tensor(outputs, device=result.device)
        # The step's end: the last output's row of ``out`` in place, else kept tile by tile.
        last = out[-1] if direct and end is None else torch.empty(width, dtype=V.dtype, device=V.device)
        if end is not None:
            end_coefficients, end_length = end[0].to(V.dtype), end[1]
            kept[-1, :end_length] = True
            last.zero_()
        for start in range(0, width, tile):
            stop = min(width, start + tile)
            target = out[:, start:stop] if direct else buffer[:, : stop - start]
            for number, (first, lower, upper) in enumerate(segments):
                if number == 0:
                    torch.mm(block[:, :upper], basis[:upper, start:stop], out=target)
                else:
                    target[first:].addmm_(block[first:, lower:upper], basis[lower:upper, start:stop])
                if end is not None and min(upper, end_length) > lower:
                    # The segment's basis rows, just read, are still in the cache.
                    rows_used = slice(lower, min(upper, end_length))
                    last[start:stop].addmv_(basis[rows_used, start:stop].T, end_coefficients[rows_used])
            if end is not None and end_length > bounds[-1]:
                rest = slice(bounds[-1], end_length)
                last[start:stop].addmv_(basis[rest, start:stop].T, end_coefficients[rest])
            if not direct:
                flat_result[rows, start:stop] = target.to(result.dtype)
                if end is None:
                    last[start:stop] = target[-1]
        return last.view(n, k)

    def _fall_back(self):
        self.window = None
        self.may_fall_back = False
        self.info.orthogonalization = "full"
        self.info.rejected_steps += 1

    def _step(self, X, reference, remaining, length, sign):
        """Build a basis at X and choose the step; returns (h, local error per column, β).

        The basis grows until the step ``remaining`` (to the end of the sweep) meets the
        tolerance tol·‖X_c‖_ref·h/length for every column c, or the basis is full; a full
        basis then takes the largest step it can, found by shrinking h on that basis.
        """
        arnoldi = self.arnoldi
        capacity = arnoldi.V.shape[0] - 1
        weights = torch.where(self.spread > 0, 1 / self.spread.clamp_min(torch.finfo(torch.float64).tiny) ** 2, 0.0)
        if bool(((self.spread == 0) | (self.spread == 1)).all()):
            weights = None  # zero columns stay zero whatever their weight
        beta = arnoldi.start(X, weights)
        per_unit_time = self.tol * reference / length
        next_check, last = self.check_every, None
        while True:
            arnoldi.extend(self.window)
            m = arnoldi.size
            if self.in_output and m == _FORESEE_AT and m < capacity:
                arnoldi, capacity = self._foresee(remaining, capacity)
            if m < next_check and m < capacity:
                continue
            if bool(arnoldi.broken):
                # Invariant subspace found (or the whole space spanned): the step is exact at any length.
                self.info.exhausted = True
                return remaining, self._local_error(sign, remaining, beta), beta
            local_error = self._local_error(sign, remaining, beta)
            excess = self._excess(local_error, per_unit_time * remaining)
            if excess <= 1:
                break
            if m == capacity:
                if not (self.in_output and self.size_limit > capacity):
                    break
                arnoldi, capacity = self._leave_output()
            next_check, last = m + self._blocks_to_next_check(m, excess, last), (m, excess)
        step, previous = remaining, None
        while excess > 1:
            self.info.rejected_steps += 1
            # err ∝ h^m and the allowance ∝ h once the series converges: excess ∝ h^(m-1).
            # Longer steps, not yet in that regime, have a smaller local order (their error
            # falls more slowly with h), so this shrink never overshoots by much.
            shrink = _SAFETY * excess ** (-1.0 / max(m - 1, 1))
            previous = (step, excess)
            step *= min(_SAFETY, max(_MIN_SHRINK, shrink))
            if step <= 1e-14 * length:
                raise RuntimeError(
                    f"Krylov step size underflow at basis size {m}: the tolerance {self.tol:g} "
                    "cannot be met (raise tol or m_max)"
                )
            local_error = self._local_error(sign, step, beta)
            excess = self._excess(local_error, per_unit_time * step)
        if previous is not None and 0 < excess < _FAR_BELOW:
            # Far below the target, with the rejected step above it: one step between the
            # two (log excess interpolated in log h, aiming at _RETRY_TARGET) costs an
            # exponential but no product, and can save a step.
            fraction = math.log(previous[1] / _RETRY_TARGET) / math.log(previous[1] / excess)
            longer = previous[0] * (step / previous[0]) ** fraction
            error = self._local_error(sign, longer, beta)
            if self._excess(error, per_unit_time * longer) <= 1:
                step, local_error = longer, error
        return step, local_error, beta

    def touch_output_blocks(self, first, stop):
        """First touch of basis blocks [first, stop) in the output rows, due anyway, by a fill:
        page faults taken inside the sparse products cost more (163842 × 3, 28 blocks: 90
        against 66 ms for a fill)."""
        self.arnoldi.V[first:stop].zero_()

    def _foresee(self, remaining, capacity):
        """At ``_FORESEE_AT`` blocks in the output rows: leave them if the basis will not fit
        (returns the recurrence and its capacity), else touch the rest of them.

        The Krylov series of exp(hA) converges only once the basis is longer than about h
        times the spread of A's spectrum, which ‖H_m‖₁ estimates from below (the flowlines'
        D_v from |V| = 10242 to 655362 and t from 0.05 to 0.4 r_M, 16 one-step calls: the
        size m a step took, h the step still to go, was h‖H_8‖₁ + 4 to 1.2 h‖H_8‖₁ + 6; after
        4 blocks h‖H_4‖₁ was 2.5 to 4 times below m, too loose to tell). Moving out then
        copies 9 blocks, not a full basis.
        """
        if capacity < self.size_limit and remaining * float(self.arnoldi.hessenberg_norm()) >= capacity:
            return self._leave_output()
        self.touch_output_blocks(_FORESEE_AT + 1, capacity + 1)
        return self.arnoldi, capacity

    def _leave_output(self):
        """Move the basis from the output rows into a buffer of its own; returns it and its capacity."""
        self.arnoldi = self.arnoldi.moved(self.size_limit, self.take_buffer())
        self.in_output = False
        return self.arnoldi, self.arnoldi.V.shape[0] - 1

    def _blocks_to_next_check(self, m, excess, last):
        """Blocks to add before the next convergence check, from this one (m, excess) and ``last``.

        Each check is an (m+1)-sized exponential, which at m ≈ 100 costs several products.
        While the estimate falls, the blocks still needed are extrapolated from the last two
        checks (log excess linear in m), and the next check comes after half of them: the
        error falls ever faster as the basis grows, so the straight line overestimates what
        is left and half of it stays short of the point of convergence. (Going straight to
        the predicted point once it is a few blocks away saves 3 of the Schrödinger
        example's 41 checks, but overshoots by 2 blocks on D_v at |V| = 163842, whose
        blocks cost ten times its checks.) The stride is at
        most max(check_every, m / 4) (so an overshoot costs at most a quarter more blocks).
        Without a fall to extrapolate: every block close to the target (excess below
        1000, where the error drops by a large factor per block), else every
        ``check_every`` blocks.
        """
        if last is None or not 0 < excess < last[1]:
            return 1 if excess < _CLOSE else self.check_every
        rate = math.log(last[1] / excess) / (m - last[0])
        needed = math.log(excess) / rate
        return int(min(max(1, needed // 2), max(self.check_every, m // 4)))

    def _local_error(self, sign, step, beta):
        """Estimated error (k,) of the current basis over a step of length ``step``."""
        return beta * self.arnoldi.error_entry(sign, step) * self.spread

    @staticmethod
    def _excess(local_error, allowance):
        """max over columns of error / allowance (0 for columns with nothing to resolve)."""
        # Not clamped to the smallest normal float: a subnormal B has subnormal allowances.
        ratio = torch.where(allowance > 0, local_error / torch.where(allowance > 0, allowance, 1.0), 0.0)
        # A step so long that exp(hH) overflows estimates NaN: that is a step to shrink, not to accept.
        return float(ratio.nan_to_num(nan=math.inf).max())
