r"""Krylov (Arnoldi) time stepping for X(t) = exp(tA) B with dense output.

For one column b (β = ‖b‖) the Arnoldi recurrence builds a basis V_m = [v_1 … v_m],
v_1 = b / β, and a Hessenberg matrix H_m with

    A V_m = V_m H_m + h_{m+1,m} v_{m+1} e_mᵀ,

and every time s of a step [0, h] is read off the same basis:

    exp(sA) b ≈ β V_m exp(s H_m) e_1.

The residual of this approximation is r(s) = β h_{m+1,m} (e_mᵀ exp(s H_m) e_1) v_{m+1} and
its error obeys e(h) = ∫_0^h exp((h − s)A) r(s) ds, so with ‖exp(sA)‖ ≤ 1

    ‖e(h)‖ ≲ err(h) = β |h_{m+1,m} e_mᵀ ∫_0^h exp(s H_m) e_1 ds| = β |[exp(h Ĥ)]_{m+1,1}|,
    Ĥ = [[H_m, 0], [h_{m+1,m} e_mᵀ, 0]]   ((m+1) × (m+1)),

one small exponential that yields the coefficients exp(h H_m) e_1 and the estimate
together.  The relation above holds for whatever basis the recurrence produced,
orthogonal or not, so the estimate stays valid under incomplete orthogonalisation;
what non-orthogonality can spoil is rounding in the sum β V_m y (cancellation when
Σ|y_i| ≫ ‖V_m y‖), which is estimated and added, and which makes ``orth="auto"`` fall
back to full Gram–Schmidt.

Design (after Expokit's ``expv``, Niesen & Wright's ``phipm`` and KIOPS):

* the k columns of B have independent bases stored together as a (k, m+1, n) buffer
  with (k, m+1, m) Hessenbergs, so one product with A advances all columns and every
  projection is one batched matrix product;
* the Krylov size adapts: the basis grows until the step to the end of the sweep meets
  the tolerance, checked every ``check_every`` vectors (a host sync there only), up to
  ``m_max``; then the step size adapts on that same basis — a rejected step size costs
  one small exponential, never a product;
* all requested times inside an accepted step come from one batched small exponential
  and one product V_m · Y;
* Hessenbergs and their exponentials are float64 even for float32 A and B;
* happy breakdown (h_{j+1,j} ≤ 100 ε ‖A‖) zeroes the next vector of that column, which
  leaves an exactly invariant leading block in H, so no per-iteration sync is needed.
"""
import torch

from .info import ExpmInfo

ORTHOGONALIZATIONS = ("auto", "full", "incomplete")

# Step-size search on a fixed basis: safety factor and the bounds of one shrink.
_SAFETY = 0.9
_MIN_SHRINK = 0.05
# Output times combined per basis product (see _Stepper._combine).
_CHUNK = 8
_EPS64 = torch.finfo(torch.float64).eps


class _Arnoldi:
    """Batched Arnoldi recurrence for k independent columns.

    Parameters
    ----------
    operator : Operator
    m_max : int
        Largest basis size; the buffers hold m_max + 1 vectors.
    k : int
        Number of columns.
    anorm : 0-d float64 tensor or None
        ‖A‖ (any norm) for the breakdown threshold; None for a matrix-free operator,
        where the largest Hessenberg entry seen so far stands in for it.
    """

    def __init__(self, operator, m_max, k, anorm):
        self.operator = operator
        self.dtype = operator.dtype
        self.V = torch.empty((k, m_max + 1, operator.n), dtype=self.dtype, device=operator.device)
        self.H = torch.zeros((k, m_max + 1, m_max), dtype=torch.float64, device=operator.device)
        self.anorm = anorm
        self.scale_seen = torch.zeros((), dtype=torch.float64, device=operator.device)
        self.breakdown_factor = 100 * torch.finfo(self.dtype).eps

    def start(self, X, beta):
        """Reset the basis to v_1 = X / β (columns with β = 0 stay zero and count as broken down)."""
        inverse = torch.where(beta > 0, 1 / beta.clamp_min(torch.finfo(torch.float64).tiny), 0.0)
        self.V[:, 0, :] = (X * inverse.to(self.dtype)).T
        self.H.zero_()
        self.size = 0
        self.broken = beta == 0

    def extend(self, window):
        """Add one vector to every column's basis.

        ``window=None`` orthogonalises against the whole basis with classical Gram–Schmidt
        run twice (CGS2: the second pass restores what cancellation lost in the first);
        an integer orthogonalises once against the last ``window`` vectors only.
        """
        j = self.size
        # The basis is stored column-major (k, m+1, n) so that projections and updates are
        # plain batched GEMVs; the product takes the k rows as they lie.
        w = self.operator.matmul_rows(self.V[:, j, :]).unsqueeze(1)  # (k, 1, n)
        first = 0 if window is None else max(0, j + 1 - window)
        basis = self.V[:, first:j + 1, :]
        coefficients = torch.bmm(basis, w.transpose(1, 2))
        w.baddbmm_(coefficients.transpose(1, 2), basis, alpha=-1)
        if window is None:
            correction = torch.bmm(basis, w.transpose(1, 2))
            w.baddbmm_(correction.transpose(1, 2), basis, alpha=-1)
            coefficients = coefficients + correction
        coefficients = coefficients.squeeze(2).to(torch.float64)
        w = w.squeeze(1)
        norm = torch.linalg.vector_norm(w, dim=1).to(torch.float64)
        if self.anorm is None:
            self.scale_seen = torch.maximum(self.scale_seen, torch.maximum(coefficients.abs().max(), norm.max()))
            anorm = self.scale_seen
        else:
            anorm = self.anorm
        self.broken = self.broken | (norm <= self.breakdown_factor * anorm)
        norm = torch.where(self.broken, 0.0, norm)
        self.H[:, first:j + 1, j] = coefficients
        self.H[:, j + 1, j] = norm
        inverse = torch.where(self.broken, 0.0, 1 / norm.clamp_min(torch.finfo(torch.float64).tiny))
        torch.mul(w, inverse.to(self.dtype).unsqueeze(1), out=self.V[:, j + 1, :])
        self.size = j + 1

    def exponentials(self, sign, steps):
        """exp(sign·s·Ĥ)[:, 0] for every s in ``steps``: (len(steps), k, size + 1) float64.

        Entries [..., :size] are the coefficients y(s) = exp(s H) e_1, entry [..., size]
        is h_{m+1,m} e_mᵀ ∫_0^s exp(u H) e_1 du (see the module docstring).
        """
        m = self.size
        k = self.H.shape[0]
        augmented = self.H.new_zeros((k, m + 1, m + 1))
        augmented[:, :m, :m] = self.H[:, :m, :m]
        augmented[:, m, m - 1] = self.H[:, m, m - 1]
        scales = torch.tensor(steps, dtype=torch.float64, device=self.H.device) * sign
        return torch.linalg.matrix_exp(scales[:, None, None, None] * augmented)[..., 0]

    def hessenberg_norm(self):
        """‖H_m‖₁ per column (k,), a lower estimate of ‖A‖₁ on the Krylov space."""
        return self.H[:, : self.size + 1, : self.size].abs().sum(1).amax(1)

    def combine(self, coefficients):
        """Y · V_m for Y of shape (k, q, m ≤ size): (k, q, n) in the working dtype."""
        return torch.bmm(coefficients.to(self.dtype), self.V[:, :coefficients.shape[2], :])


def _norm_estimate(operator):
    """‖A‖₁ for a stored matrix (breakdown scale), None for a matrix-free operator."""
    if operator.kind == "operator":
        return None
    return operator.shifted_norm1(0.0).to(torch.float64)


def expm_multiply_krylov(problem, tol, *, m_max=None, orth="auto", orth_window=2, check_every=4):
    """exp(t_i A) B for every t_i of the grid by adaptive Krylov steps with dense output.

    Parameters
    ----------
    problem : Problem
        Validated inputs (see ``_checks.make_problem``).
    tol : float
        Relative tolerance (see :func:`~torchflow.expm.expm_multiply`).
    m_max : int, optional
        Largest Krylov basis per step. Default 64 with incomplete orthogonalisation
        (its cost grows like m) and 32 with full (cost ∝ m²); capped at n.
    orth : {"auto", "full", "incomplete"}
        ``"full"``: CGS2 against the whole basis (Arnoldi). ``"incomplete"``: one pass
        against the last ``orth_window`` vectors (a Lanczos-like short recurrence, exact
        in the Arnoldi relation for any A; fastest when A is close to skew- or
        self-adjoint). ``"auto"`` (default): incomplete, switching to full for the rest
        of the sweep as soon as a step's rounding estimate (cancellation in V_m y)
        exceeds a tenth of the tolerance — the safe choice for non-normal A.
    orth_window : int
        Vectors kept in the incomplete recurrence (2 is the three-term recurrence).
    check_every : int
        Basis vectors between convergence checks (each check is one host sync).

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
    full = orth == "full"
    if m_max is None:
        m_max = 32 if full else 64
    if int(m_max) < 1:
        raise ValueError(f"m_max must be a positive integer, got {m_max}")
    operator = problem.operator
    n, k = problem.B.shape
    result = problem.new_result()
    info = ExpmInfo("krylov", tol, orthogonalization="full" if full else "incomplete")
    estimates = torch.zeros(len(problem.times), dtype=torch.float64)
    if n and k and problem.sweeps:
        arnoldi = _Arnoldi(operator, min(int(m_max), n), k, _norm_estimate(operator))
        stepper = _Stepper(arnoldi, tol, orth, int(orth_window), int(check_every), info)
        for sweep in problem.sweeps:
            stepper.run(sweep, problem.B, result, estimates)
    info.matvecs = operator.matvecs
    info.error_estimates = estimates
    info.error_estimate = float(estimates.max()) if len(estimates) else 0.0
    return result, info


class _Stepper:
    """Time stepping along one sweep; holds the orthogonalisation mode, which ``auto`` may change."""

    def __init__(self, arnoldi, tol, orth, window, check_every, info):
        self.arnoldi = arnoldi
        self.tol = tol
        self.window = None if orth == "full" else window
        self.may_fall_back = orth == "auto"
        self.check_every = check_every
        self.info = info
        self.eps = torch.finfo(arnoldi.dtype).eps

    def run(self, sweep, B, result, estimates):
        """Advance X from X(0) = B through ``sweep.times`` and write every output."""
        arnoldi = self.arnoldi
        X = B
        length = sweep.times[-1]
        tau = 0.0
        position = 0
        reference = torch.linalg.vector_norm(X, dim=0).to(torch.float64)
        accumulated = torch.zeros_like(reference)
        while position < len(sweep.times):
            beta = torch.linalg.vector_norm(X, dim=0).to(torch.float64)
            reference = torch.maximum(reference, beta)
            remaining = length - tau
            step, local_error = self._step(X, beta, reference, remaining, length, sweep.sign)
            final = step == remaining
            count = position
            while count < len(sweep.times) and (final or sweep.times[count] - tau <= step):
                count += 1
            offsets = [sweep.times[p] - tau for p in range(position, count)]
            if not offsets or offsets[-1] != step:
                offsets.append(step)
            m = arnoldi.size
            coefficients = arnoldi.exponentials(sweep.sign, offsets)[..., :m] * beta[:, None]  # (q, k, m)
            # Rounding: ε Σ|β y_i| from summing β V_m y (the v_i are unit vectors), which
            # cancellation in a non-orthogonal basis inflates, plus ε₆₄ h‖H‖₁ Σ|β y_i| from
            # the float64 exponential of h H.
            cancellation = self.eps * coefficients.abs().sum(2).max(0).values
            if self.may_fall_back and self.window is not None and bool(
                (cancellation > 0.1 * self.tol * reference).any()
            ):
                self._fall_back()
                continue  # redo the step with full orthogonalisation
            outputs = [sweep.indices[p] for p in range(position, count)]
            X, dropped, largest = self._combine(coefficients, reference, result, outputs)
            self.info.accepted_steps += 1
            self.info.krylov_sizes.append(m)
            rounding = cancellation + _EPS64 * step * arnoldi.hessenberg_norm() * coefficients.abs().sum(2).max(0).values
            accumulated = accumulated + local_error + rounding + dropped
            reference = torch.maximum(reference, largest)
            estimates[outputs] = float((accumulated / reference.clamp_min(torch.finfo(torch.float64).tiny)).max())
            position = count
            tau = length if final else tau + step

    def _combine(self, coefficients, reference, result, outputs):
        """Write β V_m y(s) of the output offsets into ``result[outputs]``.

        Returns the value at the last offset (the step's end, (n, k)), the error (k,)
        of truncating y and the largest column norms (k,) among the values; truncation: early offsets need few basis vectors (y_i(s) decays like
        (s‖A‖)^i / i!), so coefficients below 1e-2·tol·‖X‖_ref are dropped from the tail
        and the offsets, in chunks, use only the leading vectors they need; the dropped
        mass bounds the truncation error.
        """
        q, k, m = coefficients.shape
        threshold = 1e-2 * self.tol * reference
        significant = (coefficients.abs() > threshold[None, :, None]).any(1)  # (q, m)
        positions = torch.arange(1, m + 1, device=coefficients.device)
        lengths = (significant * positions).max(1).values.clamp_min(1).tolist()
        kept = torch.zeros((q, m), dtype=torch.bool, device=coefficients.device)
        largest = torch.zeros_like(reference)
        for start in range(0, q, _CHUNK):
            stop = min(q, start + _CHUNK)
            size = max(lengths[start:stop])
            kept[start:stop, :size] = True
            values = self.arnoldi.combine(coefficients[start:stop, :, :size].transpose(0, 1)).permute(1, 2, 0)
            norms = torch.linalg.vector_norm(values, dim=1).amax(0).to(torch.float64)
            largest = torch.maximum(largest, norms)
            written = outputs[start:stop]
            if written:
                result[written] = values[: len(written)]
        dropped = torch.where(kept[:, None, :], 0.0, coefficients.abs()).sum(2).max(0).values
        return values[-1], dropped, largest

    def _fall_back(self):
        self.window = None
        self.may_fall_back = False
        self.info.orthogonalization = "full"
        self.info.rejected_steps += 1

    def _step(self, X, beta, reference, remaining, length, sign):
        """Build a basis at X and choose the step; returns (h, local error per column).

        The basis grows until the step ``remaining`` (to the end of the sweep) meets the
        tolerance tol·‖X‖_ref·h/length per column, or the basis is full; a full basis
        then takes the largest step it can, found by shrinking h on that basis.
        """
        arnoldi = self.arnoldi
        capacity = arnoldi.V.shape[1] - 1
        arnoldi.start(X, beta)
        per_unit_time = self.tol * reference / length
        while True:
            arnoldi.extend(self.window)
            m = arnoldi.size
            if m % self.check_every and m < capacity:
                continue
            if bool(arnoldi.broken.all()):
                # Invariant subspace found for every column: the step is exact at any length.
                return remaining, self._local_error(sign, remaining, beta)
            local_error = self._local_error(sign, remaining, beta)
            excess = self._excess(local_error, per_unit_time * remaining)
            if excess <= 1 or m == capacity:
                break
        step = remaining
        while excess > 1:
            self.info.rejected_steps += 1
            # err ∝ h^m and the allowance ∝ h once the series converges: excess ∝ h^(m-1).
            shrink = _SAFETY * excess ** (-1.0 / max(m - 1, 1))
            step *= min(_SAFETY, max(_MIN_SHRINK, shrink))
            if step <= 1e-14 * length:
                raise RuntimeError(
                    f"Krylov step size underflow at basis size {m}: the tolerance {self.tol:g} "
                    "cannot be met (raise tol or m_max)"
                )
            local_error = self._local_error(sign, step, beta)
            excess = self._excess(local_error, per_unit_time * step)
        return step, local_error

    def _local_error(self, sign, step, beta):
        """Estimated error (k,) of the current basis over a step of length ``step``."""
        return beta * self.arnoldi.exponentials(sign, [step])[0, :, -1].abs()

    @staticmethod
    def _excess(local_error, allowance):
        """max over columns of error / allowance (0 for columns with nothing to resolve)."""
        ratio = torch.where(allowance > 0, local_error / allowance.clamp_min(torch.finfo(torch.float64).tiny), 0.0)
        return float(ratio.max())
