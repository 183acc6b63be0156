"""The covariant derivative of vertex functions along a face field: D_v ∈ R^{|V|×|V|}.

    D_v = I_FV [v]•ᵀ grad

takes the gradient of a piecewise-linear function, dots it with the field on each
face and averages back to the vertices with the area weights of I_FV:

    (D_v u)_p = Σ_{f ∋ p} A_f / (3 A_V(p)) ⟨v_f, Σ_b u(f_b) ∇φ_b⟩.

The sparsity pattern is the 1-ring (about 7 non-zeros per row on a regular mesh).
A_V D_v is the Galerkin matrix C_pq = ∫ φ_p ⟨v, ∇φ_q⟩, which is exactly skew-symmetric
for a discretely divergence-free field such as J grad f; constants are in its kernel.

:class:`CovariantDerivative` precomputes the pattern (CSR row pointers and columns),
the map from the 9|F| face-corner pairs to their CSR slots and the geometric factors
once per mesh, so a new D_v costs one batched dot product and one segment sum.
"""
import warnings

import torch

from ._sparse import csr_tensor
from .face_to_vertex import face_to_vertex_weights
from .grad import hat_gradients

# Relative size of a face's normal component |⟨v_f, N_f⟩| / |v_f| above which a field
# counts as not tangent: far above rounding, far below any intended normal part.
_TANGENT_TOLERANCE = {torch.float64: 1e-8, torch.float32: 1e-4}


class NonTangentFieldWarning(UserWarning):
    """A face field had a component along the face normals, which was discarded."""


def check_face_field(mesh, v, *, name="v"):
    """Raise a clear error unless ``v`` is a finite (|F|, 3) float tensor matching ``mesh``."""
    if not isinstance(v, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape ({mesh.n_faces}, 3), got {type(v).__name__}")
    if v.shape != (mesh.n_faces, 3):
        raise ValueError(f"{name} must have shape (|F|, 3) = ({mesh.n_faces}, 3), got {tuple(v.shape)}")
    if v.dtype != mesh.dtype:
        raise TypeError(f"{name} has dtype {v.dtype} but the mesh is {mesh.dtype}; convert one of them (mesh.to(dtype=...))")
    if v.device != mesh.device:
        raise ValueError(f"{name} is on {v.device} but the mesh is on {mesh.device}")
    finite = torch.isfinite(v).all(dim=1)
    if not bool(finite.all()):
        bad = torch.nonzero(~finite).flatten()
        raise ValueError(f"{name} has NaN or inf on {bad.numel()} faces, first: {bad[:5].tolist()}")


def tangent_defect(mesh, v):
    """(|F|,): |⟨v_f, N_f⟩| / |v_f| (0 where v_f = 0)."""
    normal = (v * mesh.face_normals).sum(1).abs()
    return normal / torch.linalg.vector_norm(v, dim=1).clamp_min(torch.finfo(v.dtype).tiny)


def check_tangent(mesh, v, *, strict=False, name="v"):
    """Warn (or raise with ``strict=True``) when ``v`` is not tangent to the faces.

    Returns the number of non-tangent faces.
    """
    defect = tangent_defect(mesh, v.detach())
    tolerance = _TANGENT_TOLERANCE[v.dtype]
    off = defect > tolerance
    n_off = int(off.sum())
    if n_off:
        first = torch.nonzero(off).flatten()[:5].tolist()
        message = (
            f"{name} is not tangent on {n_off} of {mesh.n_faces} faces (largest |<v,N>|/|v| = "
            f"{float(defect.max()):.3g} > {tolerance:g}; first faces {first})"
        )
        if strict:
            raise ValueError(message)
        warnings.warn(
            message + "; its normal component does not enter D_v and was discarded "
            "(project with torchflow.fields.project to silence this)",
            NonTangentFieldWarning,
            stacklevel=3,
        )
    return n_off


class CovariantDerivative:
    """Builds D_v = I_FV [v]•ᵀ grad for many fields on one mesh.

    Parameters
    ----------
    mesh : TriMesh
        The pattern and index maps are computed once from ``mesh.faces``. The geometric
        factors are cached too, unless ``mesh.vertices`` requires grad (then they are
        recomputed on every call, so gradients reach the positions).

    Examples
    --------
    >>> build = CovariantDerivative(mesh)
    >>> D = build(v)            # (|V|, |V|) torch.sparse_csr, differentiable in v
    >>> D @ mesh.vertices       # (|V|, 3): the flow's velocity at t = 0
    """

    def __init__(self, mesh):
        self.mesh = mesh
        n_vertices, n_faces = mesh.n_vertices, mesh.n_faces
        rows = mesh.faces.view(n_faces, 3, 1).expand(n_faces, 3, 3)
        cols = mesh.faces.view(n_faces, 1, 3).expand(n_faces, 3, 3)
        keys, self.slots = torch.unique((rows * n_vertices + cols).reshape(-1), sorted=True, return_inverse=True)
        self.col_indices = keys % n_vertices
        row_counts = torch.bincount(keys // n_vertices, minlength=n_vertices)
        self.crow_indices = torch.cat([row_counts.new_zeros(1), torch.cumsum(row_counts, 0)])
        self._cached_geometry = None if mesh.vertices.requires_grad else self._geometry(mesh.vertices)

    @classmethod
    def of(cls, mesh):
        """The builder cached on ``mesh`` (made on first use), so the pattern is computed once per mesh."""
        if "covariant_derivative" not in mesh.cache:
            mesh.cache["covariant_derivative"] = cls(mesh)
        return mesh.cache["covariant_derivative"]

    @property
    def nnz(self) -> int:
        return self.col_indices.shape[0]

    def _geometry(self, vertices):
        faces = self.mesh.faces
        if vertices is self.mesh.vertices:
            weights = face_to_vertex_weights(self.mesh)
        else:
            weights = face_to_vertex_weights(self.mesh.with_vertices(vertices))
        return hat_gradients(vertices, faces), weights

    def __call__(self, v, *, vertices=None, strict=False, check=True):
        """D_v as a ``torch.sparse_csr`` tensor of shape (|V|, |V|).

        Parameters
        ----------
        v : (|F|, 3) tensor, the mesh's dtype and device
            One tangent vector per face. A normal component has no effect on D_v
            (gradients are tangent); it triggers a :class:`NonTangentFieldWarning`, or a
            ``ValueError`` when ``strict=True``.
        vertices : (|V|, 3) tensor, optional
            Positions to use instead of the mesh's (same connectivity), e.g. ones that
            require grad.
        check : bool, default True
            Validate ``v`` (shape, dtype, finiteness, tangency). Costs two host syncs.
        """
        if check:
            check_face_field(self.mesh, v)
            check_tangent(self.mesh if vertices is None else self.mesh.with_vertices(vertices), v, strict=strict)
        if vertices is not None:
            gradients, weights = self._geometry(vertices)
        elif self._cached_geometry is not None:
            gradients, weights = self._cached_geometry
        else:
            gradients, weights = self._geometry(self.mesh.vertices)
        directional = torch.einsum("fbc,fc->fb", gradients, v)
        contributions = weights.unsqueeze(2) * directional.unsqueeze(1)
        values = contributions.new_zeros(self.nnz).index_add(0, self.slots, contributions.reshape(-1))
        n = self.mesh.n_vertices
        return csr_tensor(self.crow_indices, self.col_indices, values, (n, n))


def covariant_derivative(mesh, v, *, strict=False):
    """D_v = I_FV [v]•ᵀ grad, a ``torch.sparse_csr`` tensor of shape (|V|, |V|).

    Parameters
    ----------
    mesh : TriMesh
    v : (|F|, 3) tensor of the mesh's dtype (float32 or float64) and device
        Tangent vector per face. Differentiable with respect to ``v`` and, when
        ``mesh.vertices`` requires grad, to the positions.
    strict : bool
        Raise instead of warning when ``v`` is not tangent.

    The pattern is computed on the first call for a mesh and kept in ``mesh.cache``
    (see :meth:`CovariantDerivative.of`).
    """
    return CovariantDerivative.of(mesh)(v, strict=strict)
