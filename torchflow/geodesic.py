"""Geodesic distance from a set of vertices by the heat method (Crane, Weischedel, Wardetzky 2013).

Three steps, all built from this library's operators:

1. heat flow for a short time t:  (A_V + t L) u = δ_sources   (backward Euler, one step),
2. the unit field pointing away from the sources:  X = −∇u / |∇u|  per face,
3. the function whose gradient best fits X:  L φ = −div X,  shifted so that φ = 0 at the sources.

L is the positive semi-definite cotangent Laplacian and div = −gradᵀ G_F, so div ∘ grad = −L and
step 3 is the weak form of Δφ = ∇·X. L is singular (constants, one per connected component): one
vertex per component is pinned to 0 and removed, which leaves an SPD system whose solution still
satisfies the removed equation (the right-hand side of each component sums to zero exactly,
because 1ᵀ div = 0).

The two sparse systems are factorised once per mesh (and per t) with scipy's ``splu`` on the CPU
and cached: this is precomputation for the experiments, not a hot path, so it does not need to run
on the device or be differentiable. Every further source set costs four triangular solves.
"""
import weakref

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from .operators import cotan_laplacian, div, grad
from .sparse import to_scipy

__all__ = ["heat_geodesic"]

_CACHE = weakref.WeakKeyDictionary()


class _HeatSolver:
    """The operators and factorisations of one mesh; heat factorisations are kept per t."""

    def __init__(self, mesh):
        mass = mesh.vertex_areas.detach().cpu().numpy()
        # Unreferenced vertices have no mass and an empty Laplacian row: leave them out.
        self.used = np.flatnonzero(mass > 0)
        used_set = np.zeros(mesh.n_vertices, dtype=bool)
        used_set[self.used] = True
        self.labels = mesh.component_labels.cpu().numpy()
        self.mass = scipy.sparse.diags(mass[self.used])
        self.laplacian = to_scipy(cotan_laplacian(mesh))[self.used][:, self.used].tocsc()
        self.grad = to_scipy(grad(mesh))[:, self.used]
        self.div = to_scipy(div(mesh))[self.used]
        labels = self.labels[self.used]
        # The first referenced vertex of each component is pinned to remove the constants.
        _, pinned = np.unique(labels, return_index=True)
        self.free = np.setdiff1d(np.arange(self.used.size), pinned)
        self.poisson = scipy.sparse.linalg.splu(self.laplacian[self.free][:, self.free].tocsc())
        self.heat = {}

    def heat_solve(self, rhs, t):
        if t not in self.heat:
            self.heat[t] = scipy.sparse.linalg.splu((self.mass + t * self.laplacian).tocsc())
        return self.heat[t].solve(rhs)


def _solver(mesh):
    solver = _CACHE.get(mesh)
    if solver is None:
        solver = _CACHE[mesh] = _HeatSolver(mesh)
    return solver


def heat_geodesic(mesh, sources, *, t=None):
    """Approximate geodesic distance from ``sources`` to every vertex (heat method).

    Parameters
    ----------
    mesh : TriMesh
    sources : int, sequence of int or 1-D integer tensor
        Vertex ids of the source set (its distance is 0).
    t : float, optional
        Heat time, default ``mesh.mean_edge_length ** 2`` (Crane et al.'s choice h²). Larger t
        smooths the distance (fewer artefacts on irregular meshes, less accuracy near sources).

    Returns
    -------
    (|V|,) tensor of the mesh's dtype and device
        Distances in the mesh's units; ``inf`` on components without a source and on
        unreferenced vertices.

    Notes
    -----
    The first call on a mesh factorises two sparse |V|×|V| systems with scipy on the CPU (about
    0.1 s at 10k vertices); later calls with the same mesh and t reuse them, so hundreds of source
    sets cost milliseconds each.
    """
    solver = _solver(mesh)
    t = float(mesh.mean_edge_length**2 if t is None else t)
    if not t > 0:
        raise ValueError(f"t must be positive, got {t}")
    sources = np.unique(np.atleast_1d(np.asarray(torch.as_tensor(sources).cpu(), dtype=np.int64)))
    if sources.size == 0 or sources.min() < 0 or sources.max() >= mesh.n_vertices:
        raise ValueError(f"sources must be non-empty vertex ids in [0, {mesh.n_vertices}), got {sources.tolist()[:10]}")
    position = np.full(mesh.n_vertices, -1)
    position[solver.used] = np.arange(solver.used.size)
    if (position[sources] < 0).any():
        raise ValueError("sources must be vertices used by some face")
    delta = np.zeros(solver.used.size)
    delta[position[sources]] = 1.0
    u = solver.heat_solve(delta, t)
    gradient = (solver.grad @ u).reshape(-1, 3)
    size = np.linalg.norm(gradient, axis=1, keepdims=True)
    # Faces where the heat has not arrived (other components) have no direction.
    unit = -np.divide(gradient, size, out=np.zeros_like(gradient), where=size > 0)
    rhs = -(solver.div @ unit.reshape(-1))
    phi = np.zeros(solver.used.size)
    phi[solver.free] = solver.poisson.solve(rhs[solver.free])
    distance = np.full(mesh.n_vertices, np.inf)
    labels = solver.labels[solver.used]
    for component in np.unique(solver.labels[sources]):
        members = labels == component
        # φ is defined up to a constant per component; the sources fix it (their mean is 0).
        shift = phi[position[sources[solver.labels[sources] == component]]].mean()
        distance[solver.used[members]] = phi[members] - shift
    return torch.from_numpy(distance).to(device=mesh.device, dtype=mesh.dtype)
