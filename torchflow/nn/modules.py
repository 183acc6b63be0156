"""``torch.nn`` layers: the flow exp(s D_v) as a layer, and parameterised tangent fields.

All modules keep their per-mesh precomputation in buffers, so ``.to(device)`` and
``.double()`` move them, and accept a leading batch dimension.

* :class:`Flow` — ``Flow(mesh, t)(v, features)``: features (|V|, C) transported along
  the field v (|F|, 3): exp(s D_v) · features at n times, shape (n, |V|, C).
* :class:`FaceField` — free per-face vectors projected to the tangent planes.
* :class:`PotentialField` — v = grad f + J grad g from vertex potentials f, g.
* :class:`SpectralField` — v = Σ_k α_k grad φ_k + β_k J grad φ_k over the first k
  Laplace–Beltrami eigenfunctions (the thesis's v_LB family).
"""
import torch
from torch import nn

from .expm import expm_multiply
from .fields.spectral import combine_eigenfunction_gradients, eigenfunction_gradients
from .flowlines import default_sample_count
from .mesh import TriMesh
from .operators import CovariantDerivative, hat_gradients


def _normalized(v, face_areas):
    """v / β with β the area-weighted mean norm over the last two dims (…, |F|, 3)."""
    beta = (torch.linalg.vector_norm(v, dim=-1) * face_areas).sum(-1) / face_areas.sum()
    return v / beta.unsqueeze(-1).unsqueeze(-1)


class _MeshModule(nn.Module):
    """Holds a mesh's vertices and faces as buffers and rebuilds it where they move."""

    def __init__(self, mesh):
        super().__init__()
        if not isinstance(mesh, TriMesh):
            raise TypeError(f"mesh must be a torchflow.TriMesh, got {type(mesh).__name__}")
        self.register_buffer("vertices", mesh.vertices.detach().clone())
        self.register_buffer("faces", mesh.faces.clone())
        self._mesh = mesh

    @property
    def mesh(self):
        if self._mesh.vertices.device != self.vertices.device or self._mesh.dtype != self.vertices.dtype:
            self._mesh = TriMesh(self.vertices, self.faces, validate=False)
        return self._mesh


class Flow(_MeshModule):
    """Transport features along a tangent field: exp(s D_v) · features at n times.

    Parameters
    ----------
    mesh : TriMesh
    t : float, optional
        Final time; samples at ``linspace(0, t, n)``.
    n : int, optional
        Samples, default round(300 |t| / r_M), at least 2.
    times : 1-D sequence, optional
        Explicit times instead of t and n.
    method, tol : passed to :func:`torchflow.expm_multiply`.

    Shapes
    ------
    forward(v, features=None):
        v : (|F|, 3) or (B, |F|, 3)
        features : (|V|, C) or (B, |V|, C), default the vertex positions (C = 3, i.e.
            the flowlines from every vertex)
        returns (n, |V|, C), or (B, n, |V|, C) for a batch.

    Gradients flow to v (and through it to whatever produced it) and to the features.
    """

    def __init__(self, mesh, t=None, n=None, *, times=None, method="krylov", tol=None):
        super().__init__(mesh)
        if times is None:
            if t is None:
                raise ValueError("give the flow time t or explicit times")
            n = default_sample_count(mesh, t) if n is None else int(n)
            if n < 2:
                raise ValueError(f"n must be at least 2, got {n}")
            times = torch.linspace(0.0, float(t), n, dtype=mesh.dtype)
        elif t is not None or n is not None:
            raise ValueError("give either t (and optionally n) or times, not both")
        self.register_buffer("times", torch.as_tensor(times, dtype=mesh.dtype).reshape(-1))
        self.method, self.tol = method, tol

    def _build(self, v):
        return CovariantDerivative.of(self.mesh)(v, check=False)

    def forward(self, v, features=None):
        n_vertices, n_faces = self.vertices.shape[0], self.faces.shape[0]
        batched = v.ndim == 3
        if v.shape[-2:] != (n_faces, 3) or v.ndim not in (2, 3):
            raise ValueError(f"v must have shape (|F|, 3) or (B, |F|, 3) with |F| = {n_faces}, got {tuple(v.shape)}")
        fields = v if batched else v.unsqueeze(0)
        if features is None:
            features = self.vertices.expand(fields.shape[0], -1, -1)
        elif features.ndim == 2:
            features = features.expand(fields.shape[0], -1, -1)
        if features.ndim != 3 or features.shape[:2] != (fields.shape[0], n_vertices):
            raise ValueError(
                f"features must have shape (|V|, C) or (B, |V|, C) with |V| = {n_vertices} and B = {fields.shape[0]}, "
                f"got {tuple(features.shape)}"
            )
        outputs = [
            expm_multiply(self._build(field), feature, self.times, method=self.method, tol=self.tol)
            for field, feature in zip(fields, features)
        ]
        return torch.stack(outputs) if batched else outputs[0]

    def extra_repr(self):
        return f"n_vertices={self.vertices.shape[0]}, n_times={self.times.shape[0]}, method={self.method!r}"


class FaceField(_MeshModule):
    """A free vector per face, projected to the tangent planes.

    Parameters
    ----------
    mesh : TriMesh
    init : (|F|, 3) tensor, optional (default small random vectors)
    normalized : bool, default False
        Divide by the area-weighted mean norm.

    Shapes
    ------
    forward() -> (|F|, 3)
    """

    def __init__(self, mesh, init=None, *, normalized=False):
        super().__init__(mesh)
        if init is None:
            init = 0.01 * torch.randn(mesh.n_faces, 3, dtype=mesh.dtype, device=mesh.device)
        if init.shape != (mesh.n_faces, 3):
            raise ValueError(f"init must have shape ({mesh.n_faces}, 3), got {tuple(init.shape)}")
        self.vectors = nn.Parameter(init.detach().clone().to(mesh.dtype))
        self.register_buffer("normals", mesh.face_normals.detach().clone())
        self.register_buffer("face_areas", mesh.face_areas.detach().clone())
        self.normalized = normalized

    def forward(self):
        v = self.vectors - (self.vectors * self.normals).sum(-1, keepdim=True) * self.normals
        return _normalized(v, self.face_areas) if self.normalized else v


class PotentialField(_MeshModule):
    """v = grad f + J grad g from vertex potentials f and g (Helmholtz–Hodge form).

    Parameters
    ----------
    mesh : TriMesh
    normalized : bool, default False

    Shapes
    ------
    forward() -> (|F|, 3); parameters ``f``, ``g``: (|V|,)
    """

    def __init__(self, mesh, *, normalized=False):
        super().__init__(mesh)
        self.f = nn.Parameter(torch.zeros(mesh.n_vertices, dtype=mesh.dtype, device=mesh.device))
        self.g = nn.Parameter(torch.zeros(mesh.n_vertices, dtype=mesh.dtype, device=mesh.device))
        self.register_buffer("hat_gradients", hat_gradients(mesh.vertices, mesh.faces).detach())
        self.register_buffer("normals", mesh.face_normals.detach().clone())
        self.register_buffer("face_areas", mesh.face_areas.detach().clone())
        self.normalized = normalized

    def _gradient(self, potential):
        return torch.einsum("fac,fa->fc", self.hat_gradients, potential[self.faces])

    def forward(self):
        v = self._gradient(self.f) + torch.linalg.cross(self.normals, self._gradient(self.g), dim=-1)
        return _normalized(v, self.face_areas) if self.normalized else v


class SpectralField(_MeshModule):
    """v = Σ_k α_k grad φ_k + β_k J grad φ_k over the first k Laplace–Beltrami eigenfunctions.

    Parameters
    ----------
    mesh : TriMesh
    k : int
        Number of non-constant eigenfunctions (computed once, cached per mesh).
    normalized : bool, default True
        Divide by the area-weighted mean norm, as the thesis's v_LB.
    alpha, beta : (k,) tensors, optional initial coefficients (default uniform in
        (−0.5, 0.5) from ``torch``'s generator).

    Shapes
    ------
    forward() -> (|F|, 3); parameters ``alpha``, ``beta``: (k,)
    """

    def __init__(self, mesh, k, *, normalized=True, alpha=None, beta=None):
        super().__init__(mesh)
        self.register_buffer("eigen_gradients", eigenfunction_gradients(mesh, k).detach())
        self.register_buffer("normals", mesh.face_normals.detach().clone())
        self.register_buffer("face_areas", mesh.face_areas.detach().clone())
        for name, value in (("alpha", alpha), ("beta", beta)):
            if value is None:
                value = torch.rand(k, dtype=mesh.dtype) - 0.5
            if value.shape != (k,):
                raise ValueError(f"{name} must have shape ({k},), got {tuple(value.shape)}")
            setattr(self, name, nn.Parameter(value.detach().clone().to(device=mesh.device, dtype=mesh.dtype)))
        self.normalized = normalized

    def forward(self):
        v = combine_eigenfunction_gradients(self.eigen_gradients, self.normals, self.alpha, self.beta)
        return _normalized(v, self.face_areas) if self.normalized else v
