r"""exp(A) of small dense matrices (…, n, n) by scaling and squaring an optimised Taylor polynomial.

With s = max(0, ⌈log₂(α / θ_18)⌉), α = ‖A‖₁ (or, from n = 64 on, the smaller
max(‖A²‖₁^{1/2}, ‖A³‖₁^{1/3}), from the powers the polynomial needs anyway: see
:func:`_degree_18`),

    exp(A) ≈ T_d(A / 2^s)^(2^s),      exp(A) B ≈ T_d(A / 2^s) ⋯ T_d(A / 2^s) B,

T_d the Taylor polynomial of degree d ∈ {1, 2, 4, 8, 12, 18}, the lowest whose θ_d (the
norm up to which its truncation error is below the unit roundoff) covers ‖A‖₁ (each matrix
of a batch its own d and s), evaluated with 0, 1, 2, 3, 4 and 5 matrix products (Bader,
Blanes & Casas 2019, "Computing the matrix exponential with an optimized Taylor polynomial
approximation", Mathematics 7, 1174), the scheme and θ_d of ``torch.linalg.matrix_exp``.
Two differences: the degree-8 coefficient x7 has x3² in its denominator, which makes T_8
agree with the Taylor series through A⁸ (torch 2.13 has x3, which misses the coefficients
of A⁵ … A⁸ by up to 8e-4 and errs by up to ~2·10⁴ ε in float64 at 1-norms in
(3.4e-4, 0.05]), and less bookkeeping per call:
one thread, 7 × 7 0.16 against 0.17–0.28 ms, 45 × 45 0.31 against 0.38 ms, 100 × 100
(‖A‖₁ = 10) 0.90 against 1.20 ms. The right-hand form (:func:`matrix_exp_times`) applies
the scaled polynomial to a thin B 2^s times where that costs less than s squarings; with
the lower scaling it takes exp(A) B for randn(100, 100)/10 and B (100, 3) in 15–19% less
time than the previous version's exp(A) @ B, 5–13% less at n = 7 … 40 (one thread,
in-process alternation), with errors of 3e-15 against 1.2e-14.

The small exponentials of the Krylov steps, their error checks and adjoints, and the dense
method all go through :func:`matrix_exp`, :func:`matrix_exp_times` or
:func:`matrix_exp_column`. None is taped: callers run them on detached tensors (the
gradients of ``expm_multiply`` have their own adjoints).
"""
import math

import torch

# θ_d of degrees 1, 2, 4, 8, 12, 18 for float64 / complex128 and float32 / complex64.
_THETAS = {
    torch.float64: (2.220446049250313e-16, 2.580956802971767e-08, 3.397168839976962e-04,
                    4.991228871115323e-02, 2.996158913811580e-01, 1.090863719290036e00),
    torch.float32: (1.192092800768788e-07, 5.978858893805233e-04, 5.116619363445086e-02,
                    5.800524627688768e-01, 1.461661507209034e00, 3.010066362817634e00),
}

_SQRT_177 = 0.1330413469565007072504e2
_X3 = 2.0 / 3.0
# T_8 = I + A + y2 A² + A_8, A_4 = A²(x1 A + x2 A²), A_8 = (x3 A² + A_4)(x4 I + x5 A + x6 A² + x7 A_4).
_T8 = dict(
    x1=_X3 * (1 + _SQRT_177) / 88,
    x2=_X3 * (1 + _SQRT_177) / 352,
    x4=(-271 + 29 * _SQRT_177) / (315 * _X3),
    x5=(-11 + 11 * _SQRT_177) / (1260 * _X3),
    x6=(-99 + 11 * _SQRT_177) / (5040 * _X3),
    # x3², which matches the Taylor coefficients of A⁵ … A⁸; with one x3 (torch 2.13's
    # compute_T8) they are off by up to 8e-4, an error of ~10⁴ ε at ‖A‖₁ = 0.05 in float64.
    x7=(89 - _SQRT_177) / (5040 * _X3**2),
    y2=(857 - 58 * _SQRT_177) / 630,
)
# T_12: B_i = Σ_j b_ij A^j (j = 0 … 3); A_6 = B_3 + B_4², T_12 = B_1 + (B_2 + A_6) A_6.
_T12 = (
    (9.0198e-16, 0.46932117595418237389, -0.20099424927047284052, -0.04623946134063071740),
    (5.31597895759871264183, 1.19926790417132231573, 0.01179296240992997031, 0.01108844528519167989),
    (0.18188869982170434744, 0.05502798439925399070, 0.09351590770535414968, 0.00610700528898058230),
    (-2.0861320e-13, -0.13181061013830184015, -0.02027855540589259079, -0.00675951846863086359),
)
# T_18: B_i = Σ_j b_ij P_j over P = (I, A, A², A³, A⁶); A_9 = B_1 B_5 + B_4, T_18 = B_2 + (B_3 + A_9) A_9.
_T18 = (
    (0.0, -1.00365581030144618291e-01, -8.02924648241156932449e-03, -8.92138498045729985177e-04, 0.0),
    (0.0, 3.97849749499645077844e-01, 1.36783778460411720168e00, 4.98289622525382669416e-01,
     -6.37898194594723280150e-04),
    (-1.09676396052962061844e01, 1.68015813878906206114e00, 5.71779846478865511061e-02,
     -6.98210122488052056106e-03, 3.34975017086070470649e-05),
    (-9.04316832390810593223e-02, -6.76404519071381882256e-02, 6.75961301770459654925e-02,
     2.95552570429315521194e-02, -1.39180257516060693404e-05),
    (0.0, 0.0, -9.23364619367118555360e-02, -1.69364939002081722752e-02, -1.40086798182036094347e-05),
)


def matrix_exp(A):
    """exp(A) for a square matrix or a batch of them.

    Parameters
    ----------
    A : (..., n, n) tensor
        float32, float64, complex64 or complex128, any device; not taped.

    Returns
    -------
    (..., n, n) tensor
        Same dtype and device. Accuracy that of ``torch.linalg.matrix_exp`` (the same
        polynomials and θ_d, chosen per matrix): relative error about ε·‖A‖₁ in the working
        precision. Matrices of a batch that need the same degree and scaling are computed
        together.
    """
    return _exponential(A, None)


def matrix_exp_times(A, B):
    """exp(A) @ B for a square matrix or a batch of them, without forming exp(A) where that costs more.

    The scaled polynomial T = T_d(A / 2^s) is applied to B 2^s times instead of being
    squared s times where that is cheaper (:func:`_applying_is_cheaper`: thin B, few
    squarings; at n = 100, B (100, 3) and s = 2, four products of 15 µs against two
    squarings of 72 µs).

    Parameters
    ----------
    A : (..., n, n) tensor
        As for :func:`matrix_exp`.
    B : (n, c) or (..., n, c) tensor
        Of A's dtype and device; an (n, c) B serves every matrix of the batch.

    Returns
    -------
    (..., n, c) tensor
        exp(A) @ B, to the accuracy of :func:`matrix_exp` times ‖B‖.
    """
    return _exponential(A, B)


def matrix_exp_column(A):
    """exp(A)[..., :, 0] = exp(A) e_1 for a square matrix or a batch of them: (..., n).

    :func:`matrix_exp_times` with B = e_1 (the Krylov coefficients and their checks),
    e_1 made only where the polynomial is applied to it: elsewhere the column is read off
    exp(A), as making e_1 and the product with it cost five small operations (50 µs at n = 19).
    """
    return _exponential(A, None, first_column=True)[..., 0]


def _exponential(A, B, first_column=False):
    """exp(A), exp(A) @ B, or exp(A) e_1 as (..., n, 1) with ``first_column``."""
    if A.dim() < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"matrix_exp needs square matrices (..., n, n), got shape {tuple(A.shape)}")
    n = A.shape[-1]
    batch = A.shape[:-2]
    if B is not None:
        if B.dim() < 2 or B.shape[-2] != n:
            raise ValueError(f"B must have shape (n, c) or (..., n, c) with n = {n}, got {tuple(B.shape)}")
        B = B.expand(*batch, n, B.shape[-1])
    width = n if B is None and not first_column else 1 if first_column else B.shape[-1]
    shape = (*batch, n, width)
    if A.numel() == 0 or width == 0:
        return torch.zeros(shape, dtype=A.dtype, device=A.device) if width != n else A.clone()
    if n == 1:
        return A.exp() if B is None else A.exp() * B
    flat = A.reshape(-1, n, n)
    right = None if B is None else B.reshape(-1, n, width)
    real_dtype = A.real.dtype if A.is_complex() else A.dtype
    thetas = _THETAS[torch.float32 if torch.finfo(real_dtype).bits <= 32 else torch.float64]
    plans = [_plan(norm, thetas) for norm in flat.abs().sum(-2).amax(-1).tolist()]
    if len(plans) == 1:
        # One matrix as a matrix: a 2-D product costs half a batched one of batch 1 (3 µs against 6.6 at n = 20).
        one = _evaluate(flat[0], *plans[0], thetas[-1], None if right is None else right[0], first_column)
        return one.reshape(shape)
    if len(set(plans)) == 1:
        return _evaluate(flat, *plans[0], thetas[-1], right, first_column).reshape(shape)
    result = torch.empty((flat.shape[0], n, width), dtype=A.dtype, device=A.device)
    for plan in set(plans):
        members = torch.tensor([i for i, other in enumerate(plans) if other == plan], device=A.device)
        result[members] = _evaluate(flat[members], *plan, thetas[-1], None if right is None else right[members], first_column)
    return result.reshape(shape)


def _evaluate(A, degree, squarings, theta, B, first_column):
    """T_d(A / 2^s)^(2^s), times B or e_1 where asked, for a batch (b, n, n) that shares one plan, or one (n, n) matrix.

    For degree 18 the scaling is lowered matrix by matrix where the powers allow it
    (:func:`_degree_18`), so the matrices of the batch may end with different s.
    """
    width = 1 if first_column else A.shape[-1] if B is None else B.shape[-1]
    if degree < 0:
        return torch.full((*A.shape[:-1], width), math.nan, dtype=A.dtype, device=A.device)
    if degree == len(_THETAS[torch.float64]) - 1:
        polynomial, per_matrix = _degree_18(A, squarings, theta)
    else:
        polynomial, per_matrix = _polynomial(A, degree), [0]
    if len(set(per_matrix)) == 1:
        return _powered(polynomial, per_matrix[0], B, first_column)
    result = torch.empty((*A.shape[:-1], width), dtype=A.dtype, device=A.device)
    for count in set(per_matrix):
        members = torch.tensor([i for i, other in enumerate(per_matrix) if other == count], device=A.device)
        result[members] = _powered(polynomial[members], count, None if B is None else B[members], first_column)
    return result


def _powered(T, squarings, B, first_column):
    """T^(2^s), or T^(2^s) @ B (B = e_1 for ``first_column``), by whichever of squaring
    and applying T to B costs less."""
    width = 1 if first_column else None if B is None else B.shape[-1]
    batch = T.shape[0] if T.dim() == 3 else 1
    if width is not None and squarings and _applying_is_cheaper(batch, T.shape[-1], width, squarings):
        if first_column:
            # e_1ᵀ as a row of the transposed form below.
            result = torch.zeros((*T.shape[:-2], 1, T.shape[-1]), dtype=T.dtype, device=T.device)
            result[..., 0] = 1
        else:
            result = B.transpose(-1, -2).contiguous()
        # Thin products run about twice as fast with the thin factor on the left, both row-major.
        transposed = T.transpose(-1, -2).contiguous()
        for _ in range(2**squarings):
            result = result @ transposed
        return result.transpose(-1, -2)
    for _ in range(squarings):
        T = T @ T
    if first_column:
        return T[..., :1]
    return T if B is None else T @ B


# A small product's fixed cost in multiply-adds (about 5 µs on the CPU), and the width
# below which a product with a thin matrix costs as if it were this wide (it is bound by
# reading the square one). Fitted to one thread of MKL: n = 7 … 129, batches of 1 … 20.
_PRODUCT_OVERHEAD = 7e4
_THIN_WIDTH = 8


def _applying_is_cheaper(batch, n, columns, squarings):
    """Whether 2^s products of T with an (n, c) block cost less than s squarings of T and one such product."""
    thin = _PRODUCT_OVERHEAD + batch * n * n * max(columns, _THIN_WIDTH)
    square = _PRODUCT_OVERHEAD + batch * n**3
    return 2**squarings * thin < squarings * square + thin


#: Squarings beyond this scale A by 2^-s below the float range (1e-301): ‖A‖ of order 1e300.
MAX_SQUARINGS = 1000


def _plan(norm, thetas):
    """(degree index, squarings) for a matrix of 1-norm ``norm``; (-1, 0) for a non-finite one."""
    if not math.isfinite(norm):
        return (-1, 0)
    for index, theta in enumerate(thetas[:-1]):
        if norm <= theta:
            return (index, 0)
    squarings = max(0, math.ceil(math.log2(norm / thetas[-1])))
    if squarings > MAX_SQUARINGS:
        raise ValueError(f"exp(A) of a matrix of 1-norm {norm:.3g} would need 2^{squarings} scaling: beyond "
                         "floating point (its entries are far past any representable phase or growth); use a smaller t")
    return (len(thetas) - 1, squarings)


def _degree_18(A, squarings, theta):
    """T_18(A / 2^s') for a batch (b, n, n) or one (n, n) matrix, and each matrix's s' ≤ s (a list).

    s comes from ‖A‖₁; s' from α = max(‖A²‖₁^{1/2}, ‖A³‖₁^{1/3}) ≤ ‖A‖₁, on the powers
    the polynomial needs anyway: the backward error of T_18 is a power series from
    degree 19, bounded in terms of α as well as of ‖A‖₁ (Al-Mohy & Higham 2009, "A new
    scaling and squaring algorithm for the matrix exponential", Theorem 4.2, p = 2, for
    series from degree p(p − 1) on). A non-normal A has α well below ‖A‖₁: randn(100, 100)/10
    has ‖A‖₁ = 9.6 and α = 3.1, s' = 2 instead of 4. The powers of A/2^s are scaled
    back by powers of two, exactly. Only from n = ``_ALPHA_MIN_SIZE`` on.
    """
    X = A / 2.0**squarings if squarings else A
    X2 = X @ X
    X3 = X2 @ X
    per_matrix = [squarings] * (A.shape[0] if A.dim() == 3 else 1)
    if squarings and A.shape[-1] >= _ALPHA_MIN_SIZE:
        norms2 = X2.abs().sum(-2).amax(-1).reshape(-1).tolist()
        norms3 = X3.abs().sum(-2).amax(-1).reshape(-1).tolist()
        per_matrix = [squarings - _spare_squarings(max(a**0.5, b ** (1 / 3)), theta, squarings) for a, b in zip(norms2, norms3)]
        if any(count != squarings for count in per_matrix):
            factors = [2.0 ** (squarings - count) for count in per_matrix]
            if A.dim() == 2:
                factor = factors[0]
            else:
                factor = torch.tensor(factors, dtype=X.real.dtype, device=X.device).to(X.dtype)[:, None, None]
            X, X2, X3 = X * factor, X2 * factor**2, X3 * factor**3
    identity = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    B = _combinations(_T18, torch.stack([identity.expand_as(X), X, X2, X3, X3 @ X3]))
    A9 = B[0] @ B[4] + B[3]
    return B[1] + (B[2] + A9) @ A9, per_matrix


# Below this n the two norms of α cost more than the squarings they may save (each a
# product that costs little more than its call).
_ALPHA_MIN_SIZE = 64


def _spare_squarings(alpha, theta, squarings):
    """The largest j ≤ s with α·2^j ≤ θ (α ≤ θ: the powers are of A / 2^s)."""
    if not alpha > 0:
        return squarings
    spare = min(squarings, max(0, math.floor(math.log2(theta / alpha))))
    while spare and alpha * 2.0**spare > theta:
        spare -= 1
    return spare


def _polynomial(A, degree):
    """T_d(A) for a batch (b, n, n), d the degree of index ``degree`` < 5 (see :func:`_plan`; 18 is :func:`_degree_18`)."""
    identity = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    if degree == 0:
        return A + identity
    if degree == 1:
        return identity + A + 0.5 * (A @ A)
    if degree == 2:
        A2 = A @ A
        return identity + A + A2 @ (0.5 * identity + A / 6 + A2 / 24)
    if degree == 3:
        c = _T8
        A2 = A @ A
        A4 = A2 @ (c["x1"] * A + c["x2"] * A2)
        A8 = (_X3 * A2 + A4) @ (c["x4"] * identity + c["x5"] * A + c["x6"] * A2 + c["x7"] * A4)
        return identity + A + c["y2"] * A2 + A8
    A2 = A @ A
    B = _combinations(_T12, torch.stack([identity.expand_as(A), A, A2, A2 @ A]))
    A6 = B[2] + B[3] @ B[3]
    return B[0] + (B[1] + A6) @ A6


def _combinations(coefficients, powers):
    """(rows, …, n, n): row i is Σ_j coefficients[i][j] powers[j], one tensordot."""
    weights = torch.tensor(coefficients, dtype=powers.dtype, device=powers.device)
    return torch.tensordot(weights, powers, dims=1)
