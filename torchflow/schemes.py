"""Which derivation a flow runs: the thesis's D_v, the monotone S_v, or the first that is safe.

* ``"thesis"``: D_v = I_FV [v]•ᵀ grad (:class:`~torchflow.operators.CovariantDerivative`),
  accurate on clean meshes, unbounded on folded, open or sliver-ridden ones (thesis Fig. 6.12).
* ``"stable"``: S_v (:class:`~torchflow.operators.StableDerivative`), Metzler with zero row
  sums, so exp(t S_v) is row-stochastic for t ≥ 0: features stay within their range, column
  by column. Negative times flow S_{−v} forwards (exp(−t S_v) is not stochastic). For the
  flowlines (the coordinates) the flow also removes the chain's normal drift (see
  :func:`normal_drift`), which makes it about as accurate as the thesis's on smooth surfaces.
* ``"auto"``: the thesis's solve, kept when its samples pass :func:`range_certificate` (and,
  for flowlines, the speed bound of :func:`torchflow.flow.escaped_flowlines`); otherwise the
  stable one, with a :class:`SchemeWarning` that says why.

``docs/STABLE.md`` gives the arguments and ``benchmarks/RESULTS.md`` the measured accuracy.
"""
from dataclasses import dataclass, field
from typing import Optional

import torch

from .expm import expm_multiply
from .expm.problem import check_out
from .operators.stable_derivation import StableDerivative, safe_norm
from .sparse import csr_tensor

SCHEMES = ("auto", "thesis", "stable")

#: How far a certified flowline sample may leave the bounding box, as a fraction of its
#: diagonal: exact flowlines stay on the surface, the thesis's on clean meshes within a fraction
#: of an edge length of it, while a blow-up leaves the box by orders of magnitude.
RANGE_MARGIN = 0.1

#: The same for other features, as a fraction of each column's range. Exact transport keeps a
#: column within [min, max], but the thesis's central scheme overshoots rough features: white
#: noise on clean icospheres (162 to 2562 vertices, smooth fields, t up to 0.5 r_M) left its
#: range by up to 1.14 of the range. Blow-ups leave it by orders of magnitude.
FEATURE_RANGE_MARGIN = 2.0

#: The normal drift removed from a stable flowline at a vertex is at most this fraction of the
#: vertex's tangent speed, so a sample lies within NORMAL_DRIFT_LIMIT · |t| · max|v| of the
#: vertices' convex hull; on smooth meshes the drift is about κ h / 2 of the speed, far below.
NORMAL_DRIFT_LIMIT = 0.25


class SchemeWarning(UserWarning):
    """``scheme="auto"`` ran the stable derivation, because the thesis's flow failed its certificate."""


@dataclass
class SchemeChoice:
    """Which derivation produced a flow, and why.

    Attributes
    ----------
    scheme : str, ``"thesis"`` or ``"stable"``
    reason : str, why (the scheme asked for, or the certificate's verdict on the thesis's flow)
    escaped : (|V|,) bool tensor or None, the rows of the thesis's flow that left their range
        (None where the thesis's flow was not computed)
    """

    scheme: str
    reason: str
    escaped: Optional[torch.Tensor] = field(default=None, repr=False)


def check_scheme(scheme):
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")


def range_certificate(features, samples, tol, *, extent=None):
    """(|V|,) bool: the rows with a sample outside its column's range, widened.

    Sample s of row p and column c fails when it is not finite or lies outside
    [min_c − m_c, max_c + m_c], m_c = margin · e_c + tol · max|features_c|. For positions
    (``extent`` given: the bounding box's diagonal, so that a flat mesh's thin axis gets the
    same margin) e_c = extent and the margin is :data:`RANGE_MARGIN`; for other features e_c is
    the column's range max_c − min_c and the margin :data:`FEATURE_RANGE_MARGIN`.
    Exact transport keeps every column within [min_c, max_c], and so does the stable scheme.

    Parameters
    ----------
    features : (|V|, C) tensor, the flow's start
    samples : (n, |V|, C) tensor, the flow at n times
    tol : float, the solve's relative tolerance (the slack of a constant column)
    extent : float, optional
    """
    features, samples = features.detach(), samples.detach()
    low, high = features.amin(0), features.amax(0)
    if extent is None:
        slack = FEATURE_RANGE_MARGIN * (high - low)
    else:
        slack = torch.full_like(low, RANGE_MARGIN * float(extent))
    slack = slack + tol * torch.maximum(low.abs(), high.abs())
    # Each row's extremes over the samples (slab by slab, contiguous), then (|V|, C) tests;
    # NaN propagates through amin/amax and fails the test, written as not-inside.
    inside = (samples.amin(0) >= low - slack) & (samples.amax(0) <= high + slack)
    return ~inside.all(1)


def stable_flow(mesh, v, features, times, *, flowlines=False, check=True, strict=False, **expm_options):
    """exp(s_i S_v) · features at every time s_i, and the solver's info.

    Negative times run exp(|s| S_{−v}); a grid with both signs is solved in two parts.
    With ``flowlines=True`` (``features`` are the vertex positions) the normal drift of
    :func:`normal_drift` is removed along the way.

    Parameters
    ----------
    mesh : TriMesh
    v : (|F|, 3) tensor
    features : (|V|, C) tensor
    times : (n,) tensor
    expm_options : passed to :func:`torchflow.expm_multiply`

    Returns
    -------
    samples : (n, |V|, C) tensor
    info : the :class:`~torchflow.expm.ExpmInfo` of the last solve
    """
    steps = times[1:] - times[:-1]
    if not (bool((steps > 0).all()) or bool((steps < 0).all())):
        raise ValueError("times must be strictly monotone (increasing or decreasing, no repeated times)")
    out = expm_options.pop("out", None)
    check_out(out, features, times.shape[0], False)
    build = StableDerivative.of(mesh)
    forward = times >= 0
    parts = [(chosen, sign) for chosen, sign in ((forward, 1.0), (~forward, -1.0)) if bool(chosen.any())]
    samples, info = None, None
    for chosen, sign in parts:
        S = build(v if sign > 0 else -v, check=check, strict=strict)
        part_times = times[chosen] * sign
        if flowlines:
            augmented, start = with_normal_drift(S, build.rows, build.geometry()[1], features)
            result, info = expm_multiply(augmented, start, part_times, return_info=True, **expm_options)
            result = result[:, : mesh.n_vertices]
        else:
            result, info = expm_multiply(S, features, part_times, return_info=True, **expm_options)
        if len(parts) == 1:
            samples = result
        else:
            if samples is None:
                samples = result.new_empty((times.shape[0],) + tuple(result.shape[1:]))
            samples = samples.index_put((chosen.nonzero().flatten(),), result)
    if out is not None:
        out.copy_(samples)
        samples = out
    return samples, info


def normal_drift(S, normals, positions):
    """(|V|, 3): the part of S_v X along the vertex normals, δ_p = ⟨(S X)_p, n_p⟩ n_p, limited.

    S_v X reproduces the tangent velocity at p with a convex combination of the 1-ring's
    edges, which on a curved surface also points into it: the stable flow's samples, convex
    combinations of vertex positions, sink below the surface by about the numerical diffusion
    times the curvature. Removing the accumulated normal drift, X(t) − ∫_0^t exp(s S_v) δ ds,
    undoes that to first order. |δ_p| is limited to :data:`NORMAL_DRIFT_LIMIT` times the
    tangent part of (S X)_p, so a sample lies within that fraction of |t| · max|v| of the
    vertices' convex hull whatever the mesh.
    """
    velocity = S @ positions
    along_normal = (velocity * normals).sum(1, keepdim=True)
    tangent_speed = safe_norm(velocity - along_normal * normals).unsqueeze(1)
    limit = NORMAL_DRIFT_LIMIT * tangent_speed
    return torch.maximum(torch.minimum(along_normal, limit), -limit) * normals


def with_normal_drift(S, rows, normals, positions):
    """The augmented system whose exponential gives exp(s S) X − ∫_0^s exp(r S) δ dr.

    A = [[S, −δ], [0, 0]] of size (|V| + 3)² and B = [[X], [I₃]]: exp(s A) B has the corrected
    samples in its first |V| rows (the φ₁ identity exp(sA) = [[exp(sS), s φ₁(sS)(−δ)], [0, I]]).

    Parameters
    ----------
    S : (|V|, |V|) sparse CSR tensor, S_v
    rows : (nnz,) long tensor, the row of each of S's stored entries
    normals : (|V|, 3) tensor, unit vertex normals
    positions : (|V|, 3) tensor, X

    Returns
    -------
    A : (|V| + 3, |V| + 3) sparse CSR tensor, differentiable in S's values and δ
    B : (|V| + 3, 3) tensor
    """
    n = S.shape[0]
    delta = normal_drift(S, normals, positions)
    crow, col, values = S.crow_indices(), S.col_indices(), S.values()
    row_ids = torch.arange(n + 1, device=crow.device, dtype=crow.dtype)
    # Each row keeps its entries and gains three, in columns n, n + 1, n + 2 (after all others).
    new_crow = torch.cat([crow + 3 * row_ids, (crow[-1] + 3 * n).repeat(3)])
    kept = torch.arange(values.shape[0], device=crow.device) + 3 * rows
    added = (new_crow[1 : n + 1].long() - 3).unsqueeze(1) + torch.arange(3, device=crow.device)
    size = values.shape[0] + 3 * n
    new_col = torch.empty(size, dtype=col.dtype, device=col.device)
    new_col[kept] = col
    new_col[added.reshape(-1)] = (n + torch.arange(3, device=col.device, dtype=col.dtype)).repeat(n)
    new_values = values.new_zeros(size).index_copy(0, kept, values).index_copy(0, added.reshape(-1), -delta.reshape(-1))
    A = csr_tensor(new_crow, new_col, new_values, (n + 3, n + 3))
    B = torch.cat([positions, torch.eye(3, dtype=positions.dtype, device=positions.device)])
    return A, B
