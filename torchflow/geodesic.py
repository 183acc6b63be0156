"""Geodesic distance from a set of vertices: one entry point, ``geodesic_distance``, three methods.

``"robust"`` (the default)
    The heat method on the mesh's intrinsic Delaunay triangulation (Sharp and Crane 2020), by
    potpourri3d's ``MeshHeatMethodDistanceSolver(use_robust=True)``. Intrinsic edge flips give
    the cotangent Laplacian non-negative weights, so slivers do not bend the distance.
``"heat"``
    The plain heat method (Crane, Weischedel, Wardetzky 2013) on the mesh's own cotangent
    Laplacian, built from this library's operators:

    1. heat flow for a short time t:  (A_V + t L) u = δ_sources   (backward Euler, one step),
    2. the unit field pointing away from the sources:  X = −∇u / |∇u|  per face,
    3. the function whose gradient best fits X:  L φ = −div X,  shifted so that φ = 0 at the sources.

    L is the positive semi-definite cotangent Laplacian and div = −gradᵀ G_F, so div ∘ grad = −L
    and step 3 is the weak form of Δφ = ∇·X. L is singular (constants, one per connected
    component): one vertex per component is pinned to 0 and removed, which leaves an SPD system
    whose solution still satisfies the removed equation (the right-hand side of each component
    sums to zero exactly, because 1ᵀ div = 0). On meshes with slivers (negative cotangent
    weights) this distance can fall far below the straight-line distance.
``"exact"``
    Exact polyhedral geodesics (the MMP algorithm of Surazhsky et al. 2005, by tvb-gdist),
    optionally only out to ``max_distance``: the reference for small geodesic balls.

Measured against ``"exact"`` on the shared meshes (benchmarks/experiments/geodesic_comparison.py,
table in benchmarks/RESULTS.md): both heat methods are off by 2–3 % of r_M on the balls of radius
0.6 r_M of four clean meshes, alike; on the frog's slivers the plain one goes negative and puts
28× more faces wrongly into a ball of radius 0.4 r_M than ``"robust"``, which is also the faster.

Everything runs on the CPU and is not differentiable: this is precomputation for the
experiments, not a hot path. The heat methods' precomputation (factorisations, the intrinsic
triangulation) runs once per mesh and is kept in ``mesh.cache``; further source sets reuse it.
"""
import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import scipy.spatial
import torch

from .operators import cotan_laplacian, div, grad
from .sparse import to_scipy
from .vertex_ids import as_vertex_ids

__all__ = ["geodesic_distance", "METHODS"]

#: The methods of ``geodesic_distance``.
METHODS = ("robust", "heat", "exact")


def _cached(mesh, key, build):
    """The solver ``key`` of ``mesh``, built by ``build(mesh)`` on first use; kept in ``mesh.cache``."""
    solvers = mesh.cache.get("heat_geodesic", dict)
    if key not in solvers:
        solvers[key] = build(mesh)
    return solvers[key]


def _import(module, package, method):
    try:
        return __import__(module)
    except ImportError as error:
        raise ImportError(
            f"geodesic_distance(method={method!r}) needs {package} ({error}); pip install {package}"
        ) from error


class _Vertices:
    """The referenced vertices of a mesh, their compact ids and connected components."""

    def __init__(self, mesh):
        mass = mesh.vertex_areas.detach().cpu().numpy()
        # Unreferenced vertices have no area: every method leaves them out (distance inf).
        self.used = np.flatnonzero(mass > 0)
        self.position = np.full(mesh.n_vertices, -1)
        self.position[self.used] = np.arange(self.used.size)
        self.labels = mesh.component_labels.cpu().numpy()
        self.points = mesh.vertices.detach().cpu().numpy().astype(np.float64)
        self.faces = mesh.faces.cpu().numpy()


class _HeatSolver:
    """Operators and factorisations of the plain heat method; heat factorisations kept per t."""

    def __init__(self, mesh):
        vertices = _cached(mesh, "vertices", _Vertices)
        used = vertices.used
        mass = mesh.vertex_areas.detach().cpu().numpy()
        self.mass = scipy.sparse.diags(mass[used])
        self.laplacian = to_scipy(cotan_laplacian(mesh))[used][:, used].tocsc()
        self.grad = to_scipy(grad(mesh))[:, used]
        self.div = to_scipy(div(mesh))[used]
        # The first referenced vertex of each component is pinned to remove the constants.
        _, pinned = np.unique(vertices.labels[used], return_index=True)
        self.free = np.setdiff1d(np.arange(used.size), pinned)
        self.poisson = scipy.sparse.linalg.splu(self.laplacian[self.free][:, self.free].tocsc())
        self.heat = {}

    def __call__(self, sources, t):
        """φ on the referenced vertices (compact ids), up to a constant per component."""
        if t not in self.heat:
            self.heat[t] = scipy.sparse.linalg.splu((self.mass + t * self.laplacian).tocsc())
        delta = np.zeros(self.mass.shape[0])
        delta[sources] = 1.0
        u = self.heat[t].solve(delta)
        gradient = (self.grad @ u).reshape(-1, 3)
        size = np.linalg.norm(gradient, axis=1, keepdims=True)
        # Faces where the heat has not arrived (other components) have no direction.
        unit = -np.divide(gradient, size, out=np.zeros_like(gradient), where=size > 0)
        rhs = -(self.div @ unit.reshape(-1))
        phi = np.zeros(self.mass.shape[0])
        phi[self.free] = self.poisson.solve(rhs[self.free])
        return phi


class _RobustSolver:
    """One potpourri3d robust heat solver per connected component (it has no notion of several)."""

    def __init__(self, mesh):
        pp3d = _import("potpourri3d", "potpourri3d", "robust")
        vertices = _cached(mesh, "vertices", _Vertices)
        face_labels = vertices.labels[vertices.faces[:, 0]]
        self.parts = {}
        for component in np.unique(face_labels):
            faces = vertices.faces[face_labels == component]
            members = np.unique(faces)
            local = np.searchsorted(members, faces)
            solver = pp3d.MeshHeatMethodDistanceSolver(vertices.points[members], local, use_robust=True)
            self.parts[component] = (members, solver)

    def __call__(self, sources, labels, distance):
        """Fill ``distance`` (|V|,) on the components of ``sources`` (vertex ids)."""
        for component in np.unique(labels[sources]):
            members, solver = self.parts[component]
            local = np.searchsorted(members, sources[labels[sources] == component])
            distance[members] = solver.compute_distance_multisource(local.tolist())


def _exact(vertices, sources, limit, distance):
    """Fill ``distance`` (|V|,) with the exact distance (tvb-gdist), inf beyond ``limit``.

    gdist rebuilds its mesh on every call, so with a finite ``limit`` it gets only the faces a
    geodesic shorter than ``limit`` can cross (frog, 0.6 r_M: 0.17 s per source instead of 0.25 s):
    a point of such a geodesic is within ``limit`` of a source in space, so a face it crosses has a
    corner within ``limit`` plus the face's longest edge. Every distance up to
    ``limit`` is the whole mesh's.
    """
    gdist = _import("gdist", "tvb-gdist", "exact")
    points, faces = vertices.points, vertices.faces
    if np.isfinite(limit):
        straight, _ = scipy.spatial.cKDTree(points[sources]).query(points)
        corners = points[faces]
        longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(1)
        faces = faces[straight[faces].min(1) <= limit + longest]
    members = np.unique(faces)
    exact = gdist.compute_gdist(
        points[members], np.searchsorted(members, faces).astype(np.int32),
        source_indices=np.searchsorted(members, sources).astype(np.int32),
        max_distance=limit if np.isfinite(limit) else 1e100,
    )
    # Unreached vertices (beyond the limit, other components) come back as inf or gdist's 1e100.
    distance[members] = np.where(exact <= limit, exact, np.inf)


def geodesic_distance(mesh, sources, *, method="robust", t=None, max_distance=None):
    """Geodesic distance from ``sources`` to every vertex.

    Parameters
    ----------
    mesh : TriMesh
    sources : int, sequence of int, 1-D integer array/tensor, or (|V|,) bool mask
        The source set (its distance is 0, to rounding for the heat methods): vertex ids of any
        integer type, or a mask True at the sources. Floats are refused, not truncated.
    method : {"robust", "heat", "exact"}
        ``"robust"``: heat method on the intrinsic Delaunay triangulation (potpourri3d);
        ``"heat"``: plain heat method on the mesh's cotangent Laplacian (no extra package);
        ``"exact"``: exact polyhedral geodesics (tvb-gdist, ``pip install tvb-gdist``).
        See the module docstring for what each costs and how they compare.
    t : float, optional
        Heat time of ``method="heat"``, default ``mesh.mean_edge_length ** 2`` (Crane et al.'s
        h²). Larger t smooths the distance (fewer artefacts on irregular meshes, less accuracy
        near sources). The robust method uses potpourri3d's own h² on its triangulation.
    max_distance : float, optional
        With ``method="exact"``: stop there; vertices further away get ``inf``. The exact
        algorithm then runs only on the faces within that distance in space: much faster for
        small balls.

    Returns
    -------
    (|V|,) tensor of the mesh's dtype and device
        Distances in the mesh's units; ``inf`` on components without a source, on
        unreferenced vertices, and (``"exact"``) beyond ``max_distance``.

    Raises
    ------
    TypeError
        Sources that are not integers or a boolean mask (floats, None, text).
    ValueError
        For an unknown method, an option the method does not take, a mask of the wrong length, or
        sources that are not referenced vertex ids.
    ImportError
        When the method's package (potpourri3d, tvb-gdist) is not installed.

    Notes
    -----
    The heat methods build their solver on the first call per mesh, on the CPU (heat: two
    sparse factorisations, ~1 s at 17k vertices; robust: ~0.5 s), then cost 15–25 ms per
    source set. The exact method has no precomputation and costs ~2 s per source set on the
    whole of a 17k-vertex mesh, ~0.2 s out to ``max_distance`` = 0.6 r_M.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if t is not None and method != "heat":
        raise ValueError(f"t is the heat time of method='heat'; method={method!r} does not take it")
    if max_distance is not None and method != "exact":
        raise ValueError(f"max_distance is an option of method='exact', not of method={method!r}")
    vertices = _cached(mesh, "vertices", _Vertices)
    sources = np.unique(as_vertex_ids(sources, mesh.n_vertices, name="sources").cpu().numpy())
    if sources.size == 0 or sources.min() < 0 or sources.max() >= mesh.n_vertices:
        raise ValueError(f"sources must be non-empty vertex ids in [0, {mesh.n_vertices}), got {sources.tolist()[:10]}")
    if (vertices.position[sources] < 0).any():
        raise ValueError("sources must be vertices used by some face")
    labels = vertices.labels
    distance = np.full(mesh.n_vertices, np.inf)
    if method == "heat":
        t = float(mesh.mean_edge_length**2 if t is None else t)
        if not t > 0:
            raise ValueError(f"t must be positive, got {t}")
        phi = _cached(mesh, "heat", _HeatSolver)(vertices.position[sources], t)
        used_labels = labels[vertices.used]
        for component in np.unique(labels[sources]):
            members = used_labels == component
            # φ is defined up to a constant per component; the sources fix it (their mean is 0).
            shift = phi[vertices.position[sources[labels[sources] == component]]].mean()
            distance[vertices.used[members]] = phi[members] - shift
    elif method == "robust":
        _cached(mesh, "robust", _RobustSolver)(sources, labels, distance)
    else:
        limit = np.inf if max_distance is None else float(max_distance)
        if not limit > 0:
            raise ValueError(f"max_distance must be positive, got {max_distance}")
        _exact(vertices, sources, limit, distance)
    return torch.from_numpy(distance).to(device=mesh.device, dtype=mesh.dtype)
