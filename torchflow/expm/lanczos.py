r"""Global Lanczos recurrence for Hermitian or skew-Hermitian A (A = ±Aᴴ), with eigen-exponentials.

For A = c·M with M Hermitian (c = 1 for Hermitian A; c = −i, M = iA, for skew-Hermitian
A) the blocks V_1 = B / β, V_2, … of the Krylov space of M follow the three-term recurrence

    β_j V_{j+1} = M V_j − α_j V_j − β_{j−1} V_{j−1},   α_j = ⟨V_j, M V_j⟩_w (real), β_j = ‖·‖_w,

one product and a few passes over blocks per step (no Gram–Schmidt against the basis),
and M V_m = V_m T_m + β_m V_{m+1} e_mᵀ with T_m real symmetric tridiagonal, so that

    A V_m = V_m H_m + c β_m V_{m+1} e_mᵀ,   H_m = c T_m,

the same Arnoldi relation the Krylov stepper, its error estimate and the exact adjoint
read (:mod:`.krylov`, :mod:`.trajectory`). One eigendecomposition of T_m = Q Λ Qᵀ
(m × m, real) then gives, for every trial step and every output time s at once,

    exp(s H_m) e_1 = Q exp(s c Λ) Qᵀ e_1,
    c β_m e_mᵀ ∫_0^s exp(u H_m) e_1 du = c β_m Σ_j Q_{mj} Q_{1j} s φ(s c λ_j),   φ(z) = (e^z − 1)/z,

instead of a small matrix exponential per trial (for skew-Hermitian A, exp(s c Λ) is
unitary and the eigen-vectors are orthogonal to rounding: the coefficients err by about
ε‖sA‖, the level of any method). T_m is symmetric by construction, which an Arnoldi
Hessenberg matrix of a skew-Hermitian A is only to rounding.

No reorthogonalisation by default (the window of the incomplete Arnoldi recurrence is
the three terms): the basis loses orthogonality once Ritz values converge, which leaves
the approximation of exp(sA)B and its error estimate intact (Druskin & Knizhnerman 1991;
Greenbaum 1989 for the finite-precision recurrence). ``window=None`` reorthogonalises
every block against the whole basis (CGS2, keeping T tridiagonal), the stepper's
fall-back and its mode for n ≤ ``krylov.FULL_BELOW``, where n blocks span the space.

M's products: for Hermitian A, A's own; for skew-Hermitian A, those of iA
(:meth:`~.linear_operator.Operator.rotated`: a complex CSR A = −iH with H real becomes
the real H, applied to the real view of the blocks, no complex multiply pass). The
inner products and updates run on the real views of the blocks (with real coefficients
the recurrence is real-linear): a dot product for α_j, two axpys (the previous blocks,
each split over torch's threads), a norm and a scaling per block, on views made once
(the Schrödinger example's 254 blocks: 33 against 52 ms a call outside the products,
where one ``addmv``, a coefficient tensor and fresh views cost as much as the arithmetic). The
scalars go to the host (two syncs per block, cheap on the CPU; the products dominate on
a GPU), and H is written when it is read. (β_j² = ‖W‖² − α_j² − β_{j−1}² from the same
pass as α_j would save two passes, but it amplifies the normalisation error by about
2α_j²/β_j² per block: on the Schrödinger example the basis lost its norms within 10 blocks.)
"""

import numpy as np
import torch

from .krylov import Arnoldi, dots

STRUCTURES = ("hermitian", "skew-hermitian")


class Lanczos(Arnoldi):
    """Lanczos recurrence on M = A (Hermitian A) or M = iA (skew-Hermitian A): the Arnoldi interface.

    Parameters
    ----------
    operator : Operator
        A, Hermitian or skew-Hermitian (not checked here: see :mod:`.structure`). A
        skew-Hermitian A must be complex (M = iA is).
    m_max, k, buffer, unit
        As for :class:`~.krylov.Arnoldi` (α_j, β_j are kept in A's units, the recurrence
        runs on u·M).
    structure : {"hermitian", "skew-hermitian"}

    ``H`` is H_m = c T_m (dense, written from α, β when read: by the stepper once per
    step and by the adjoint's records); ``exponentials`` reads one eigendecomposition of
    T_m per basis size.
    """

    def __init__(self, operator, m_max, k, buffer=None, structure="hermitian", unit=1.0):
        if structure not in STRUCTURES:
            raise ValueError(f"Lanczos structure must be one of {STRUCTURES}, got {structure!r}")
        if structure == "skew-hermitian" and not operator.dtype.is_complex:
            raise ValueError("the Lanczos recurrence of a skew-Hermitian A needs complex blocks (M = iA is complex)")
        self.alphas, self.betas, self._written, self.size = [], [], 0, 0
        super().__init__(operator, m_max, k, buffer, unit)
        self.structure = structure
        self.factor = 1.0 if structure == "hermitian" else -1j
        self.product = operator if structure == "hermitian" else operator.rotated()
        # Real views of the blocks: the recurrence is real-linear (real α_j, β_j).
        real = torch.view_as_real(self.V) if self.V.is_complex() else self.V
        self.flat = real.reshape(m_max + 1, -1)
        # The blocks and their flat real views made once: a view costs a few µs, and each
        # block's recurrence takes several (the Schrödinger example: 254 blocks a call).
        self.blocks, self.rows = self.V.unbind(0), self.flat.unbind(0)
        self._eigen = None

    def like(self, buffer, m_max=None):
        return Lanczos(self.operator, self.m_max if m_max is None else m_max, self.k, buffer, self.structure, self.unit)

    def _continue_from(self, other):
        # H is written from α and β when read (from column 0: nothing written here yet).
        for name in ("start_weights", "weights", "root_weights", "real_weights", "size", "broken", "scale", "scale_seen"):
            setattr(self, name, getattr(other, name))
        self.alphas, self.betas = list(other.alphas), list(other.betas)

    @property
    def H(self):
        """H_m = c T_m in the (m_max + 1) × m_max Hessenberg layout, up to the current size."""
        H = self._hessenberg
        first, size = self._written, self.size
        if first < size:
            columns = torch.arange(first, size, device=H.device)
            alphas = torch.tensor(self.alphas[first:size], dtype=torch.float64, device=H.device) * self.factor
            betas = torch.tensor(self.betas[max(first - 1, 0):size], dtype=torch.float64, device=H.device) * self.factor
            below = betas[1:] if first > 0 else betas
            H[columns, columns] = alphas.to(H.dtype)
            H[columns + 1, columns] = below.to(H.dtype)
            above = columns[columns > 0]
            H[above - 1, above] = betas[: len(above)].to(H.dtype)
            self._written = size
        return H

    @H.setter
    def H(self, value):
        self._hessenberg = value

    def start(self, X, weights):
        self._eigen = None
        self.alphas, self.betas, self._written, self.size = [], [], 0, 0
        beta = super().start(X, weights)
        self.broken = bool(self.broken)
        self.scale = 0.0
        real_weights = None if self.weights is None else self.start_weights.to(self.flat.dtype)
        if real_weights is not None and self.V.is_complex():
            real_weights = real_weights[:, None]  # (k, 1) against (n, k, 2): both parts of column c
        self.real_weights = real_weights
        return beta

    def _real_dual(self, j):
        """The flat real vector whose dot product with a flat real block is Re⟨V_j, ·⟩_w."""
        if self.real_weights is None:
            return self.rows[j]
        view = torch.view_as_real(self.V[j]) if self.V.is_complex() else self.V[j]
        return (view * self.real_weights).reshape(-1)

    def extend(self, window):
        """Add one block: the three-term recurrence (``window`` an integer), or with full
        reorthogonalisation (``window=None``, CGS2 against the whole basis)."""
        j = self.size
        self._eigen = None
        self.product.matmul_into(self.blocks[j], self.blocks[j + 1])
        flat = self.rows[j + 1]
        unit = self.unit
        if unit != 1.0:
            flat.mul_(unit)
        # α and the norm below in the units of uM; the lists keep M's (divided by u, exactly).
        alpha = float(torch.dot(self._real_dual(j), flat))
        # Two axpys with the scalars as they are (torch splits each over the threads; one
        # addmv over the two blocks runs on one, and needs its coefficients as a tensor).
        flat.add_(self.rows[j], alpha=-alpha)
        if j:
            flat.add_(self.rows[j - 1], alpha=-self.betas[j - 1] * unit)
        if window is None:
            # Hermitian products (complex blocks): the rounding has components along i·V_i too.
            n, k = self.V.shape[1:]
            basis = self.V[: j + 1].view(j + 1, n * k)
            w = self.V[j + 1]
            for _ in range(2):
                w.view(n * k).addmv_(basis.T, dots(basis, self._dual(w)), alpha=-1)
        norm = float(self.norm(self.V[j + 1]))
        self.scale = max(self.scale, abs(alpha), norm)
        self.broken = self.broken or norm <= float(self.breakdown_factor) * self.scale
        if window is None and j + 1 == self.n:
            self.broken = True
        if self.broken:
            norm = 0.0
        self.alphas.append(alpha / unit)
        self.betas.append(norm / unit)
        flat.mul_(0.0 if self.broken else 1 / norm)
        self.size = j + 1

    def _eigendecomposition(self):
        """(λ, Q) of T_m as NumPy arrays, m = size, computed once per size.

        On the host, where α and β are, by ``torch.linalg.eigh`` of the dense T (torch's
        LAPACK): 1.5 ms at m = 128 on the Schrödinger example's T, residual and
        orthogonality ~1e-15. Not scipy's ``eigh_tridiagonal``: its default (LAPACK's
        divide-and-conquer ``stevd``, 1.2 ms) calls a threaded GEMM of numpy's OpenBLAS,
        whose idle workers then spin for a while and take a core from torch's threads
        (the Schrödinger example with two torch threads on two cores: 0.35–0.42 against
        0.29–0.35 s a call, fresh processes alternating), and its ``stemr`` (MRRR, 1.0 ms)
        leaves Q orthogonal to only 1e-13 on that T, whose Ritz values cluster.
        """
        m = self.size
        if self._eigen is None or self._eigen[0] != m:
            alphas = torch.tensor(self.alphas, dtype=torch.float64)
            betas = torch.tensor(self.betas[: m - 1], dtype=torch.float64)
            T = torch.diag(alphas) + torch.diag(betas, 1) + torch.diag(betas, -1)
            lam, Q = torch.linalg.eigh(T)
            self._eigen = (m, lam.numpy(), Q.numpy())
        return self._eigen[1:]

    def error_entry(self, sign, step):
        """|[exp(sign·step·Ĥ) e_1]_{m+1}| (a float): the error estimate's one entry, on the host.

        |c β_m Σ_j Q_{mj} Q_{1j} s φ(s c λ_j)| from λ and the first and last rows of Q, in
        NumPy where the eigendecomposition already is: a convergence check costs the
        eigendecomposition and a few vector operations, and moves nothing to the blocks'
        device (the Schrödinger example's 41 checks: 31 against 35–48 ms a call through the
        coefficients' torch path, one thread).
        """
        m = self.size
        lam, Q = self._eigendecomposition()
        z = (sign * step * self.factor) * lam
        nonzero = z != 0
        phi = np.ones_like(z)
        # An entry that overflows is inf, as in torch, which the stepper reads as "too long a step".
        with np.errstate(over="ignore", invalid="ignore"):
            phi[nonzero] = np.expm1(z[nonzero]) / z[nonzero]
            return abs(step * self.betas[m - 1] * np.dot(phi, Q[m - 1] * Q[0]))

    def exponentials(self, sign, steps):
        """exp(sign·s·Ĥ)[:, 0] for every s in ``steps``: (len(steps), size + 1), as :meth:`Arnoldi.exponentials`.

        From one eigendecomposition of T_m: exp(s H) e_1 = Q exp(s c Λ) Qᵀ e_1 and the
        last entry c β_m Σ_j Q_{mj} Q_{1j} s φ(s c λ_j) (module docstring).
        """
        m = self.size
        device = self.V.device
        lam, Q = (torch.from_numpy(array).to(device) for array in self._eigendecomposition())
        dtype = self._hessenberg.dtype
        s = torch.tensor(steps, dtype=torch.float64, device=lam.device)[:, None]
        z = (sign * s * lam).to(dtype) * self.factor  # (q, m): s c λ_j
        first = Q[0].to(dtype)
        coefficients = (torch.exp(z) * first) @ Q.T.to(dtype)  # (q, m)
        safe = torch.where(z == 0, torch.ones_like(z), z)
        phi = torch.where(z == 0, torch.ones_like(z), torch.expm1(z) / safe)
        last = (phi * s.to(dtype) * (Q[m - 1].to(dtype) * first)).sum(1) * (self.betas[m - 1] * self.factor * sign)
        return torch.cat([coefficients, last[:, None]], dim=1)
