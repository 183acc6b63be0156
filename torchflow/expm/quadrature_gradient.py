r"""∂A by composite Gauss–Legendre quadrature, for methods that record no steps.

    ∂A = s ∫_0^{τ_last} λ(σ) y(σ)ᵀ dσ,   y(σ) = exp(sσA) B,  λ(σ) = Σ_{τ_j ≥ σ} exp(s(τ_j − σ)Aᵀ) G_j,

on every grid interval, with y and λ solved at the nodes from the nearest known state
(:class:`SolvedPath`). With Ã = A − μI (μ = tr A / n; the shift cancels in λ yᵀ) and
ρ = max(‖Ã‖₁, ‖Ã‖_∞) ≥ ‖Ã‖₂, Q Gauss nodes on a piece of length η err by at most

    c_Q (2ρη)^{2Q} · η max ‖λ‖‖y‖,   c_Q = (Q!)⁴ / ((2Q + 1) ((2Q)!)³);

each interval is split into P equal pieces of Q ≤ ``MAX_ORDER`` nodes, the pair with
the fewest nodes P·Q for which c_Q (2ρh/P)^{2Q} ≤ tol (:func:`quadrature_rule`).
"""
import bisect
import functools
import math

import numpy as np
import torch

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


class SolvedPath:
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


class NodeQuadrature:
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
