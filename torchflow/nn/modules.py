"""``torch.nn`` layers: the flow exp(s D_v) as a layer, and parameterised tangent fields.

The mesh-bound modules keep their per-mesh precomputation in buffers, so ``.to(device)``
and ``.double()`` move them.

* :class:`Flow` — ``Flow(mesh, t)(v, features)``: features (|V|, C) transported along
  the field v (|F|, 3): exp(s D_v) · features at n times, shape (n, |V|, C).
* :class:`FaceField` — free per-face vectors projected to the tangent planes.
* :class:`PotentialField` — v = grad f + J grad g from vertex potentials f, g.
* :class:`SpectralField` — v = Σ_k α_k grad φ_k + β_k J grad φ_k over the first k
  Laplace–Beltrami eigenfunctions (the thesis's v_LB family).
* :class:`MLPField` — one network for every mesh: per-face features (position, normal,
  vertex features) → MLP → a vector projected to the face; it holds no mesh.

``Flow`` also comes mesh-free, ``Flow(t=...)(mesh, v, features)``, like
:func:`torchflow.nn.functional.flow`.

Checkpoints
-----------
A mesh-bound module's ``state_dict()`` holds its mesh (``vertices``, ``faces``), its
per-mesh buffers (``normals`` and ``face_areas``, with ``hat_gradients`` or
``eigen_gradients``), its parameters, and a ``Flow``'s sample ``times``, all plain tensors:
``torch.save(module.state_dict(), path)`` and ``module.load_state_dict(torch.load(path))``
need nothing more (torch's default ``weights_only=True``). Loading is restoring: a module
built on another mesh of the same sizes then computes on the loaded mesh, exactly as the
module that was saved. With ``strict=False``, per-mesh buffers missing from the state dict
are rebuilt from the loaded mesh; per-mesh buffers that come without their mesh are not
used (the module keeps its mesh and its own buffers, with a :class:`CheckpointWarning`
where they differ). A state dict of other sizes gets torch's size-mismatch error.

A whole module, ``torch.save(module, path)``, is pickled without the mesh object (it is
rebuilt from the buffers, so what the mesh had cached, e.g. a geodesic solver, is not
written). Load it with ``torch.load(path, weights_only=False)``, for files you trust, or
with torch's default and the module's class allowed::

    with torch.serialization.safe_globals([torchflow.nn.SpectralField]):
        module = torch.load(path)

(for an :class:`MLPField` also ``torch.nn.Sequential``, ``torch.nn.Linear`` and the
activation's class, ``torch.nn.SiLU`` by default).
"""
import math
import warnings

import torch
from torch import nn

from .. import time_grid
from ..fields.ops import face_gradient, mean_norm, tangential
from ..fields.spectral import combine_eigenfunction_gradients, eigenfunction_gradients
from ..mesh import TriMesh
from ..operators import hat_gradients
from ..schemes import check_scheme
from . import functional


def _normalized(v, face_areas):
    """v / β with β the area-weighted mean norm over the last two dims (…, |F|, 3).

    A zero field has no direction to keep: raise rather than return 0/0 = NaN.
    """
    beta = mean_norm(v, face_areas)
    if bool((beta == 0).any()):
        raise ValueError(
            "the field is zero on every face, so normalized=True (v / mean|v|) is undefined; "
            "start from nonzero parameters or use normalized=False"
        )
    return v / beta.unsqueeze(-1).unsqueeze(-1)


def _initial_parameter(name, value, shape, mesh):
    """``value`` as a Parameter of the module, after checking it: refused, not cast, when it
    has another dtype or device than the mesh (as every tensor input of torchflow)."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape}, got {type(value).__name__}")
    if tuple(value.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(value.shape)}")
    if value.dtype != mesh.dtype:
        raise TypeError(f"{name} has dtype {value.dtype} but the mesh is {mesh.dtype}; convert one of them")
    if value.device != mesh.device:
        raise ValueError(f"{name} is on {value.device} but the mesh is on {mesh.device}")
    return nn.Parameter(value.detach().clone())


class CheckpointWarning(UserWarning):
    """A state dict gave per-mesh buffers without their mesh: the module kept its own."""


class _MeshModule(nn.Module):
    """Holds a mesh's vertices and faces as buffers and rebuilds it where they move or load.

    Subclasses list their per-mesh buffers in ``_MESH_BUFFERS`` (computed by
    :meth:`_mesh_buffer`), so that a load which brings a mesh brings or rebuilds them too.
    """

    _MESH_BUFFERS = ()

    def __init__(self, mesh):
        super().__init__()
        if not isinstance(mesh, TriMesh):
            raise TypeError(f"mesh must be a torchflow.TriMesh, got {type(mesh).__name__}")
        self.register_buffer("vertices", mesh.vertices.detach().clone())
        self.register_buffer("faces", mesh.faces.clone())
        self._mesh = mesh

    @property
    def mesh(self):
        """The :class:`~torchflow.TriMesh` of the buffers ``vertices`` and ``faces`` (not validated again)."""
        mesh = self._mesh
        if mesh is None or mesh.vertices.device != self.vertices.device or mesh.dtype != self.vertices.dtype:
            self._mesh = self._buffers_mesh()
        return self._mesh

    def _buffers_mesh(self):
        # Copies: a later load writes into the buffers in place, and must not change (nor leave
        # stale caches on) a mesh already handed out.
        return TriMesh(self.vertices.detach().clone(), self.faces.clone(), validate=False)

    def _mesh_buffer(self, name, mesh):
        """The per-mesh buffer ``name`` computed on ``mesh`` (detached)."""
        return {"normals": mesh.face_normals, "face_areas": mesh.face_areas}[name].detach().clone()

    def _register_mesh_buffers(self, mesh):
        """Register the per-mesh buffers computed on ``mesh``, but those a subclass registered first."""
        for name in self._MESH_BUFFERS:
            if name not in self._buffers:
                self.register_buffer(name, self._mesh_buffer(name, mesh))

    def _load_from_state_dict(self, state_dict, prefix, *args):
        if self.vertices is None:  # a mesh-free Flow
            return super()._load_from_state_dict(state_dict, prefix, *args)

        def loads(name):
            # torch copies an entry only where its shape fits (and reports the others).
            value = state_dict.get(prefix + name)
            return isinstance(value, torch.Tensor) and value.shape == getattr(self, name).shape

        mesh_loads = loads("vertices") or loads("faces")
        loaded = [name for name in self._MESH_BUFFERS if loads(name)]
        # Buffers of a mesh the state dict does not hold describe some other mesh: keep our own.
        own = {} if mesh_loads else {name: getattr(self, name).clone() for name in loaded}
        super()._load_from_state_dict(state_dict, prefix, *args)
        if mesh_loads:
            self._mesh = self._buffers_mesh()
            for name in self._MESH_BUFFERS:
                if name not in loaded:
                    setattr(self, name, self._mesh_buffer(name, self._mesh))
            return
        differ = [name for name, value in own.items() if not _close(getattr(self, name), value)]
        for name, value in own.items():
            setattr(self, name, value)
        if differ:
            warnings.warn(
                f"{type(self).__name__}.load_state_dict: the state dict has {', '.join(prefix + n for n in differ)} "
                f"but not the mesh ({prefix}vertices, {prefix}faces) they were computed on, and they differ "
                "from this module's: kept the module's mesh and its own buffers (load the mesh too to restore "
                "the saved module)",
                CheckpointWarning,
                stacklevel=4,
            )

    def __getstate__(self):
        # The mesh object (and whatever it has cached, some of it not picklable) is rebuilt from
        # the buffers on first use.
        state = super().__getstate__()
        if "_mesh" in state:
            state["_mesh"] = None
        return state


def _close(a, b):
    """Equal up to rounding (the same mesh's geometry computed on another device or dtype)."""
    scale = float(b.abs().max()) if b.numel() else 0.0
    return torch.allclose(a.to(b), b, rtol=0, atol=torch.finfo(b.dtype).eps ** 0.5 * scale)


class Flow(_MeshModule):
    """Transport features along a tangent field: exp(s D_v) · features at n times.

    Bound to one mesh, ``Flow(mesh, t)(v, features)``; mesh-free,
    ``Flow(t=...)(mesh, v, features)`` for any mesh per call (a list of meshes is a
    batch). Both call :func:`torchflow.nn.functional.flow`.

    Parameters
    ----------
    mesh : TriMesh, optional
        Binds the layer to this mesh (kept as buffers, so ``.to`` and ``.double()``
        move it). Leave it out for a mesh-free layer.
    t : float or 0-d tensor, optional
        Final time; samples at ``linspace(0, t, n)``. A tensor that requires grad (e.g. an
        ``nn.Parameter``, which becomes the layer's) is learnable: the output's gradient reaches it.
    n : int
        Samples, at least 2; required with t (the output's size is part of a model; the
        default of :func:`torchflow.flowlines`, round(300 |t| / r_M), would vary with the mesh).
    times : 1-D sequence, optional
        Explicit times instead of t and n.
    method, tol, batch, scheme : passed to :func:`torchflow.nn.functional.flow` (``scheme``
        default ``"auto"``: the thesis's D_v where its output stays bounded, the monotone S_v
        otherwise).
    return_info : bool
        ``forward`` also returns a :class:`~torchflow.nn.functional.FlowInfo` (the scheme each
        field ran, and why; the amplification max|out| / max|features|).

    Shapes
    ------
    forward(v, features=None) when bound, forward(mesh, v, features=None) when mesh-free:
        v : (|F|, 3) or (B, |F|, 3)
        features : (|V|, C) or (B, |V|, C), default the vertex positions (C = 3, i.e.
            the flowlines from every vertex)
        returns (n, |V|, C), or (B, n, |V|, C) for a batch; lists for a list of meshes;
            with ``return_info=True`` a pair (that, FlowInfo).

    Gradients flow to v (and through it to whatever produced it) and to the features.
    """

    def __init__(self, mesh=None, t=None, n=None, *, times=None, method="krylov", tol=None, batch="auto",
                 scheme="auto", return_info=False):
        if mesh is not None and not isinstance(mesh, TriMesh):
            raise TypeError(
                f"mesh must be a torchflow.TriMesh or None, got {type(mesh).__name__}; "
                "for a mesh-free layer write Flow(t=...)"
            )
        if batch not in functional.BATCH_MODES:
            raise ValueError(f"batch must be one of {functional.BATCH_MODES}, got {batch!r}")
        check_scheme(scheme)
        t, n, times = time_grid.check_grid(t, n, times, require_n=True)
        learnable = isinstance(t, torch.Tensor)
        if mesh is not None and learnable:
            # A time that requires grad stays what it is (a Parameter is one of the layer's):
            # the times are formed from it on every call.
            _MeshModule.__init__(self, mesh)
            self.register_buffer("times", None)
        elif mesh is not None:
            _MeshModule.__init__(self, mesh)
            self.register_buffer("times", time_grid.sample_times(mesh, t, n, times))
            t = n = None
        else:
            # A mesh-free layer with t keeps it and picks n per mesh (when not given).
            nn.Module.__init__(self)
            self.register_buffer("vertices", None)
            self.register_buffer("faces", None)
            self.register_buffer("times", times)
        self.t, self.n = t, n
        self.method, self.tol, self.batch = method, tol, batch
        self.scheme, self.return_info = scheme, return_info

    def forward(self, *args, **kwargs):
        if self.vertices is not None:
            return self._forward(self.mesh, *args, **kwargs)
        return self._forward(*args, **kwargs)

    def _forward(self, mesh, v, features=None):
        grid = {"times": self.times} if self.times is not None else {"t": self.t, "n": self.n}
        return functional.flow(mesh, v, features, method=self.method, tol=self.tol, batch=self.batch,
                               scheme=self.scheme, return_info=self.return_info, **grid)

    def extra_repr(self):
        if self.vertices is None:
            where = "mesh-free, " + (f"t={float(self.t):g}, n={self.n}" if self.times is None else f"n_times={self.times.shape[0]}")
        else:
            grid = f"learnable t, n={self.n}" if self.times is None else f"n_times={self.times.shape[0]}"
            where = f"n_vertices={self.vertices.shape[0]}, {grid}"
        return f"{where}, method={self.method!r}, batch={self.batch!r}, scheme={self.scheme!r}"


class FaceField(_MeshModule):
    """A free vector per face, projected to the tangent planes.

    Parameters
    ----------
    mesh : TriMesh
    init : (|F|, 3) tensor of the mesh's dtype and device, optional (default small random vectors)
    normalized : bool, default False
        Divide by the area-weighted mean norm.

    Shapes
    ------
    forward() -> (|F|, 3)
    """

    _MESH_BUFFERS = ("normals", "face_areas")

    def __init__(self, mesh, init=None, *, normalized=False):
        super().__init__(mesh)
        if init is None:
            init = 0.01 * torch.randn(mesh.n_faces, 3, dtype=mesh.dtype, device=mesh.device)
        self.vectors = _initial_parameter("init", init, (mesh.n_faces, 3), mesh)
        self._register_mesh_buffers(mesh)
        self.normalized = normalized

    def forward(self):
        v = tangential(self.vectors, self.normals)
        return _normalized(v, self.face_areas) if self.normalized else v


class PotentialField(_MeshModule):
    """v = grad f + J grad g from vertex potentials f and g (Helmholtz–Hodge form).

    Parameters
    ----------
    mesh : TriMesh
    normalized : bool, default False
        Divide by the area-weighted mean norm (a zero field then raises a ValueError).
    f, g : (|V|,) tensors of the mesh's dtype and device, optional
        Initial potentials. Default zeros (the identity flow) when not normalized; when
        normalized, a zero field has no direction, so the default is the linear functions
        f = a·x, g = b·x with a, b drawn from ``torch``'s generator (a smooth nonzero
        field on any curved or flat mesh, almost surely).

    Shapes
    ------
    forward() -> (|F|, 3); parameters ``f``, ``g``: (|V|,)
    """

    _MESH_BUFFERS = ("hat_gradients", "normals", "face_areas")

    def __init__(self, mesh, *, normalized=False, f=None, g=None):
        super().__init__(mesh)
        for name, value in (("f", f), ("g", g)):
            if value is None:
                if normalized:
                    value = mesh.vertices.detach() @ torch.randn(3, dtype=mesh.dtype).to(mesh.device)
                else:
                    value = torch.zeros(mesh.n_vertices, dtype=mesh.dtype, device=mesh.device)
            setattr(self, name, _initial_parameter(name, value, (mesh.n_vertices,), mesh))
        self._register_mesh_buffers(mesh)
        self.normalized = normalized

    def _mesh_buffer(self, name, mesh):
        if name == "hat_gradients":
            return hat_gradients(mesh.vertices, mesh.faces).detach()
        return super()._mesh_buffer(name, mesh)

    def forward(self):
        gradient_f = face_gradient(self.hat_gradients, self.faces, self.f)
        gradient_g = face_gradient(self.hat_gradients, self.faces, self.g)
        v = gradient_f + torch.linalg.cross(self.normals, gradient_g, dim=-1)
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
    alpha, beta : (k,) tensors of the mesh's dtype and device, optional initial coefficients (default uniform in
        (−0.5, 0.5) from ``torch``'s generator).

    Shapes
    ------
    forward() -> (|F|, 3); parameters ``alpha``, ``beta``: (k,)
    """

    _MESH_BUFFERS = ("eigen_gradients", "normals", "face_areas")

    def __init__(self, mesh, k, *, normalized=True, alpha=None, beta=None):
        super().__init__(mesh)
        # Registered first: its k is the argument here, the buffer's own width afterwards.
        self.register_buffer("eigen_gradients", eigenfunction_gradients(mesh, k).detach())
        self._register_mesh_buffers(mesh)
        for name, value in (("alpha", alpha), ("beta", beta)):
            if value is None:
                value = (torch.rand(k, dtype=mesh.dtype) - 0.5).to(mesh.device)
            setattr(self, name, _initial_parameter(name, value, (k,), mesh))
        self.normalized = normalized

    def _mesh_buffer(self, name, mesh):
        if name == "eigen_gradients":
            return eigenfunction_gradients(mesh, self.eigen_gradients.shape[-1]).detach()
        return super()._mesh_buffer(name, mesh)

    def forward(self):
        v = combine_eigenfunction_gradients(self.eigen_gradients, self.normals, self.alpha, self.beta)
        return _normalized(v, self.face_areas) if self.normalized else v


def _characteristic_length(face_areas):
    """r_M = sqrt(A_M / 4π) as a 0-d tensor: on the autograd graph of the vertices, unlike
    ``TriMesh.characteristic_length`` (a float)."""
    return torch.sqrt(face_areas.sum() / (4 * math.pi))


class MLPField(nn.Module):
    """One network for the fields of many meshes: per-face features → MLP → tangent vector.

    The input of face f is its centroid, centred at the mesh's area-weighted centroid
    c_M and divided by r_M (so the weights see every mesh at one scale), its unit normal,
    and the mean over its corners of optional per-vertex features:

        v_f = r_M · P_f MLP([(x_f − c_M) / r_M, N_f, mean_{p ∈ f} h_p]),   P_f = I − N_f N_fᵀ

    (the factor r_M makes a rotation ω × (x − c_M) a fixed function of the inputs on
    meshes of any size). The weights hold no mesh: ``forward(mesh)`` works on any mesh.

    Parameters
    ----------
    vertex_features : int, default 0
        C, the number of per-vertex input channels.
    hidden : sequence of int, default (64, 64)
        Widths of the hidden layers.
    activation : callable returning an nn.Module, default ``nn.SiLU``
    normalized : bool, default False
        Divide each mesh's field by its area-weighted mean norm.
    dtype : torch.dtype, default torch.float64
        The dtype of the meshes it is used on (not ``torch.get_default_dtype()``): meshes are
        float64 unless asked otherwise (``TriMesh.load``, the built-in meshes), because the
        geometry of slivers needs it; pass ``torch.float32`` for float32 meshes.

    Shapes
    ------
    forward(mesh, vertex_features=None):
        vertex_features : (|V|, C), or (B, |V|, C) for B fields on the mesh
        returns (|F|, 3) (or (B, |F|, 3)), tangent to the faces; a list of meshes (and of
        features) gives a list.
    """

    def __init__(self, vertex_features=0, hidden=(64, 64), *, activation=nn.SiLU, normalized=False, dtype=torch.float64):
        super().__init__()
        if int(vertex_features) != vertex_features or vertex_features < 0:
            raise ValueError(f"vertex_features must be a non-negative integer, got {vertex_features!r}")
        self.vertex_features = int(vertex_features)
        widths = [6 + self.vertex_features, *hidden]
        layers = []
        for width_in, width_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(width_in, width_out, dtype=dtype), activation()]
        layers.append(nn.Linear(widths[-1], 3, dtype=dtype))
        self.mlp = nn.Sequential(*layers)
        self.normalized = normalized

    def face_inputs(self, mesh, vertex_features=None):
        """(|F|, 6 + C), or (B, |F|, 6 + C) for (B, |V|, C) features: the network's input on each face of ``mesh``."""
        if not isinstance(mesh, TriMesh):
            raise TypeError(f"mesh must be a torchflow.TriMesh, got {type(mesh).__name__}")
        dtype = self.mlp[0].weight.dtype
        if mesh.dtype != dtype:
            raise TypeError(f"mesh is {mesh.dtype} but the network is {dtype}; convert one of them")
        areas = mesh.face_areas
        centroids = mesh.face_centroids
        centre = (centroids * areas.unsqueeze(1)).sum(0) / areas.sum()
        inputs = [(centroids - centre) / _characteristic_length(areas), mesh.face_normals]
        if self.vertex_features:
            if vertex_features is None:
                raise ValueError(f"this network takes vertex_features of shape (|V|, {self.vertex_features})")
            shape = tuple(getattr(vertex_features, "shape", ()))
            if not isinstance(vertex_features, torch.Tensor) or shape[-2:] != (mesh.n_vertices, self.vertex_features) or (
                    len(shape) not in (2, 3)):
                raise ValueError(
                    f"vertex_features must have shape ({mesh.n_vertices}, {self.vertex_features}) or "
                    f"(B, {mesh.n_vertices}, {self.vertex_features}), got {shape}"
                )
            if vertex_features.dtype != dtype:
                raise TypeError(f"vertex_features has dtype {vertex_features.dtype} but the network is {dtype}")
            # The mean over each face's corners, for every batch entry: (…, |F|, C).
            corner_means = vertex_features[..., mesh.faces.reshape(-1), :].unflatten(-2, (mesh.n_faces, 3)).mean(-2)
            inputs = [x.expand(*corner_means.shape[:-1], x.shape[-1]) for x in inputs] + [corner_means]
        elif vertex_features is not None:
            raise ValueError("this network was built with vertex_features=0 and takes no vertex features")
        return torch.cat(inputs, dim=-1)

    def forward(self, mesh, vertex_features=None):
        if isinstance(mesh, (list, tuple)):
            features = [None] * len(mesh) if vertex_features is None else vertex_features
            if len(features) != len(mesh):
                raise ValueError(f"give one vertex_features tensor per mesh ({len(mesh)}), got {len(features)}")
            return [self(m, h) for m, h in zip(mesh, features)]
        raw = self.mlp(self.face_inputs(mesh, vertex_features))
        v = _characteristic_length(mesh.face_areas) * tangential(raw, mesh.face_normals)
        return _normalized(v, mesh.face_areas) if self.normalized else v

    def extra_repr(self):
        return f"vertex_features={self.vertex_features}, normalized={self.normalized}"
