"""A monotone (upwind) derivation along a face field: S_v ∈ R^{|V|×|V|}, whose flow cannot blow up.

The thesis's D_v = I_FV [v]•ᵀ grad is a central scheme: its off-diagonal entries take
both signs, and on folded, open or sliver-ridden meshes exp(t D_v) can amplify by many
orders of magnitude (thesis Fig. 6.12). S_v is built to be a *Metzler matrix with zero
row sums*: every off-diagonal entry is ≥ 0 and

    (S_v)_pp = −Σ_{q ≠ p} (S_v)_pq,

so exp(t S_v) (t ≥ 0) is row-stochastic: nonnegative, rows summing to 1. Hence every
sample of every flowline is a convex combination of vertex positions (it stays in the
mesh's convex hull), a feature's values stay within their range [min, max] (column by
column), and constants are exact. ``docs/STABLE.md`` gives the argument.

The rule per vertex p (the wedge rule of :mod:`torchflow.tracer`, on the 1-ring):

1. the vertex velocity u_p = Σ_f I_FV(p, f) v_f (the thesis's averaged field at p), with
   its tangent part u_p − ⟨u_p, n_p⟩ n_p, n_p the area-weighted vertex normal;
2. the 1-ring edges e_q = x_q − x_p projected onto p's tangent plane, at angles θ_q from u_p;
3. the closest edge on either side of u_p, L (smallest θ ≥ 0) and R (largest θ ≤ 0): when
   they span less than π − :data:`WEDGE_MARGIN`, the unique α, γ ≥ 0 with α P e_L + γ P e_R = P u_p are row p's
   entries (columns L and R), so S_v X reproduces the tangent velocity at p exactly;
4. otherwise (a boundary vertex whose field points off the surface, or a gap of nearly π or
   more in the projected ring) the nearer of L and R within 90° of u_p carries u_p's component
   along it, and a vertex with neither, or with a vanishing tangent velocity, stays put;
5. a row whose rates sum to more than :data:`RATE_LIMIT` · |u_p| / ℓ_p (a wedge with an edge
   much shorter than the mean edge length ℓ_p at p, as on slivers) is scaled down to that
   sum: the flow slows at that vertex instead of making exp(t S_v) stiff.

This is first order in the edge length (Godunov's theorem: no linear monotone scheme does
better), and diffusive: on a curved surface the convex combinations sit inside it by about
the numerical diffusion times the curvature. The entries are smooth functions of v and the
vertex positions away from the finitely many fields where the choice of L and R changes, so
S_v is differentiable almost everywhere in both.

The pattern is the thesis's 1-ring pattern (:class:`~torchflow.operators.CovariantDerivative`),
shared with it, so the two matrices can be compared or mixed entry by entry.
"""
import torch

from .._gather import dot_rows, gather_rows
from ..field_checks import check_face_field, check_tangent
from ..sparse import csr_tensor
from .averaging import face_to_vertex_weights
from .derivation import CovariantDerivative

#: A row's total rate Σ_q (S_v)_pq is at most RATE_LIMIT · |u_p| / ℓ_p (ℓ_p the mean edge length
#: at p): the rate of a wedge whose edges are a quarter of the mean edge length.
RATE_LIMIT = 4.0

#: A wedge spans at most π − WEDGE_MARGIN (radians). Near π its two edges are nearly opposite
#: and the rates that reproduce u_p grow like 1 / sin(gap); exactly π is common (a straight
#: boundary, a flat mesh), where rounding would flip the row between two rules.
WEDGE_MARGIN = 0.1


class StableDerivative:
    """Builds the monotone derivation S_v for many fields on one mesh.

    Parameters
    ----------
    mesh : TriMesh
        The 1-ring pattern is :class:`CovariantDerivative`'s, computed once per mesh; the
        entries' rows and edge vectors are kept too, unless ``mesh.vertices`` requires grad.

    Examples
    --------
    >>> build = StableDerivative.of(mesh)
    >>> S = build(v)            # (|V|, |V|) torch.sparse_csr, Metzler with zero row sums
    >>> S @ mesh.vertices       # (|V|, 3): the tangent velocity the rule reproduces at each vertex
    """

    def __init__(self, mesh):
        self.mesh = mesh
        pattern = CovariantDerivative.of(mesh)
        self.crow_indices, self.col_indices = pattern.crow_indices, pattern.col_indices
        self.diagonal_slots = pattern.diagonal_slots
        counts = self.crow_indices[1:] - self.crow_indices[:-1]
        self.rows = torch.repeat_interleave(torch.arange(mesh.n_vertices, device=mesh.device), counts.long())
        self.columns = self.col_indices.long()
        self.is_diagonal = self.rows == self.columns
        self._cached_geometry = None if mesh.vertices.requires_grad else self._geometry(mesh.vertices)

    @classmethod
    def of(cls, mesh):
        """The builder cached on ``mesh`` (made on first use)."""
        return mesh.cache.get("stable_derivative", lambda: cls(mesh))

    @property
    def nnz(self) -> int:
        return self.col_indices.shape[0]

    def _geometry(self, vertices):
        """(edges (nnz, 3), vertex normals (|V|, 3), I_FV weights (|F|, 3), mean edge lengths (|V|,))
        at these positions, differentiable in them."""
        mesh = self.mesh if vertices is self.mesh.vertices else self.mesh.with_vertices(vertices)
        edges = gather_rows(vertices, self.columns) - gather_rows(vertices, self.rows)
        # The diagonal's zero edge adds nothing to the sum and is left out of the count.
        lengths = torch.segment_reduce(safe_norm(edges) * ~self.is_diagonal, "sum", offsets=self.crow_indices)
        counts = torch.segment_reduce((~self.is_diagonal).to(edges.dtype), "sum", offsets=self.crow_indices)
        return edges, vertex_normals(mesh), face_to_vertex_weights(mesh), lengths / counts.clamp_min(1)

    def geometry(self, vertices=None):
        """(edges (nnz, 3), vertex normals (|V|, 3), I_FV weights (|F|, 3), mean edge lengths (|V|,)):
        the cached ones, or those of ``vertices`` (or of positions that require grad)."""
        if vertices is not None:
            return self._geometry(vertices)
        if self._cached_geometry is not None:
            return self._cached_geometry
        return self._geometry(self.mesh.vertices)

    def __call__(self, v, *, vertices=None, strict=False, check=True):
        """S_v as a ``torch.sparse_csr`` tensor of shape (|V|, |V|).

        Parameters
        ----------
        v : (|F|, 3) tensor, the mesh's dtype and device
            One tangent vector per face (a normal component is dropped with the vertex
            velocity's, and triggers a :class:`NonTangentFieldWarning`, or a ``ValueError``
            with ``strict=True``).
        vertices : (|V|, 3) tensor, optional
            Positions to use instead of the mesh's (same connectivity), e.g. ones that
            require grad.
        check : bool, default True
            Validate ``v`` (shape, dtype, finiteness, tangency).
        """
        if check:
            check_face_field(self.mesh, v, finite=False)
            mesh = self.mesh if vertices is None else self.mesh.with_vertices(vertices)
            check_tangent(mesh, v, strict=strict, finite=True)
        edges, normals, weights, local_lengths = self.geometry(vertices)
        velocity = vertex_velocity(self.mesh.faces, weights, v, self.mesh.n_vertices)
        off_diagonal = wedge_coefficients(
            edges, normals, velocity, local_lengths, self.rows, self.is_diagonal, self.crow_indices
        )
        row_sums = torch.segment_reduce(off_diagonal, "sum", offsets=self.crow_indices)
        slots = self.diagonal_slots
        values = off_diagonal.index_add(0, slots.slot, gather_rows(row_sums, slots.vertex), alpha=-1)
        n = self.mesh.n_vertices
        return csr_tensor(self.crow_indices, self.col_indices, values, (n, n))


def safe_norm(x):
    """(N,): the lengths of the rows of x (N, 3), with a finite zero gradient at a zero row."""
    return torch.sqrt(dot_rows(x, x).clamp_min(torch.finfo(x.dtype).tiny))


def vertex_normals(mesh):
    """(|V|, 3): unit area-weighted vertex normals, Σ_{f ∋ p} A_f N_f normalised (zero where that sum vanishes)."""
    corners = mesh.faces.reshape(-1)
    summed = torch.zeros_like(mesh.vertices).index_add(0, corners, mesh._face_cross.repeat_interleave(3, dim=0))
    return summed / safe_norm(summed).unsqueeze(1)


def vertex_velocity(faces, weights, v, n_vertices):
    """(|V|, 3): u_p = Σ_{f ∋ p} I_FV(p, f) v_f, the field averaged to the vertices as in D_v."""
    contributions = (weights.unsqueeze(2) * v.unsqueeze(1)).reshape(-1, 3)
    return v.new_zeros(n_vertices, 3).index_add(0, faces.reshape(-1), contributions)


def wedge_coefficients(edges, normals, velocity, local_lengths, rows, is_diagonal, crow_indices):
    """(nnz,): the off-diagonal entries of S_v on the 1-ring pattern (zero on the diagonal).

    Parameters
    ----------
    edges : (nnz, 3) tensor, x_q − x_p for every stored entry (p, q)
    normals : (|V|, 3) tensor, unit vertex normals n_p
    velocity : (|V|, 3) tensor, vertex velocities u_p
    local_lengths : (|V|,) tensor, the mean length ℓ_p of the edges at each vertex
    rows : (nnz,) long tensor, the row p of every entry
    is_diagonal : (nnz,) bool tensor
    crow_indices : (|V| + 1,) CSR row pointers of the pattern
    """
    dtype = edges.dtype
    tiny = torch.finfo(dtype).tiny
    tangent = velocity - dot_rows(velocity, normals).unsqueeze(1) * normals
    speed = safe_norm(tangent)
    moving = speed > torch.finfo(dtype).eps * speed.detach().amax().clamp_min(tiny)
    along = tangent / speed.clamp_min(tiny).unsqueeze(1)
    across = torch.linalg.cross(normals, along, dim=1)
    x = dot_rows(edges, gather_rows(along, rows))
    y = dot_rows(edges, gather_rows(across, rows))

    with torch.no_grad():
        angle = torch.atan2(y, x)
        infinity = torch.tensor(float("inf"), dtype=dtype, device=edges.device)
        left_angle = torch.segment_reduce(
            torch.where((angle >= 0) & ~is_diagonal, angle, infinity), "min", offsets=crow_indices
        )
        right_angle = torch.segment_reduce(
            torch.where((angle <= 0) & ~is_diagonal, angle, -infinity), "max", offsets=crow_indices
        )
        # Each side's entry by its position in the pattern (-1 where the side is empty; rows of
        # isolated vertices reduce over nothing to 0, and their zero velocity selects nothing).
        position = torch.arange(angle.shape[0], device=angle.device, dtype=torch.float64)
        no_entry = torch.tensor(-1.0, dtype=torch.float64, device=angle.device)

        def entry_at(side_angle):
            chosen = ~is_diagonal & (angle == gather_rows(side_angle, rows))
            index = torch.segment_reduce(torch.where(chosen, position, no_entry), "max", offsets=crow_indices)
            return index.clamp_min(0).long()

        left, right = entry_at(left_angle), entry_at(right_angle)
        wedge = (left_angle - right_angle < torch.pi - WEDGE_MARGIN) & (left_angle > 0) & (right_angle < 0)
        aligned = left_angle == 0
        # Without a wedge around u_p: the nearer side within 90°, carrying u_p's component along it.
        nearer_left = left_angle <= -right_angle
        projected = ~wedge & ~aligned & torch.where(nearer_left, left_angle, -right_angle).lt(torch.pi / 2)
        use_left = moving & (aligned | wedge | (projected & nearer_left))
        use_right = moving & (wedge | (projected & ~nearer_left))

    x_left, y_left, x_right, y_right = x[left], y[left], x[right], y[right]
    # α P e_L + γ P e_R = |P u| along: α y_L + γ y_R = 0 and α x_L + γ x_R = |P u|.
    determinant = x_right * y_left - x_left * y_right
    safe_determinant = torch.where(wedge, determinant, torch.ones_like(determinant))
    # Aligned or projected: the side's edge e carries the component |P u| cos θ along P e,
    # which is a coefficient of |P u| x / |P e|² (x = |P e| cos θ).
    projected_left = speed * x_left / (x_left**2 + y_left**2).clamp_min(tiny)
    projected_right = speed * x_right / (x_right**2 + y_right**2).clamp_min(tiny)
    alpha = torch.where(wedge, -speed * y_right / safe_determinant, projected_left)
    gamma = torch.where(wedge, speed * y_left / safe_determinant, projected_right)
    alpha = torch.where(use_left, alpha, torch.zeros_like(alpha))
    gamma = torch.where(use_right, gamma, torch.zeros_like(gamma))
    # A wedge with a tiny edge needs rates near |u| / |e|, which make exp(t S_v) stiff (a Krylov
    # step may not be longer than about 1 / ‖S_v‖): such rows are scaled down to the limit, so
    # the flow slows there instead.
    limit = RATE_LIMIT * speed / local_lengths.clamp_min(tiny)
    scale = torch.clamp(limit / (alpha + gamma).clamp_min(tiny), max=1.0)
    return torch.zeros_like(x).index_add(0, left, alpha * scale).index_add(0, right, gamma * scale)
