"""Triangle meshes as torch tensors, with cached geometry and topology.

A :class:`TriMesh` holds vertex positions X (|V|×3, float32 or float64) and faces
F (|F|×3, long, counter-clockwise seen from outside). Everything derived from them
(normals, areas, edges, boundary, components) is computed once, on the mesh's device
and dtype, and kept in the mesh's one cache (``mesh.cache``, :mod:`torchflow.mesh_cache`).
Meshes are treated as immutable: ``.to()``, ``.with_vertices()`` and ``.repair()``
return new meshes.
"""
from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
import torch

from . import topology
from ._gather import gather_rows
from .mesh_cache import MeshCache, derived
from .validation import MeshError, checked_mesh, repair_mesh

_FLOAT_DTYPES = (torch.float32, torch.float64)
#: Edges per chunk of :attr:`TriMesh.local_edge_lengths`: 1.5 MB temporaries in float64.
_EDGE_CHUNK = 2**16


_META = ("meta tensors hold no values, and a mesh's validation and geometry need them: build the mesh on "
         "'cpu' or 'cuda' (torch.device('meta') is for shape tracing only)")


def _as_vertex_tensor(vertices, dtype, device):
    if isinstance(vertices, np.ndarray):
        if not np.issubdtype(vertices.dtype, np.floating):
            raise MeshError(f"vertices must be a float array, got dtype {vertices.dtype}")
        vertices = torch.from_numpy(np.ascontiguousarray(vertices))
    elif not isinstance(vertices, torch.Tensor):
        raise TypeError(f"vertices must be a torch.Tensor or numpy array, got {type(vertices).__name__}")
    if vertices.layout != torch.strided:
        raise TypeError(f"vertices must be a dense tensor, got layout {vertices.layout} (use .to_dense())")
    if dtype is None and vertices.dtype == torch.float16:
        raise MeshError("vertices must be float32 or float64, got torch.float16")
    if vertices.device.type == "meta":
        raise MeshError(_META)
    return vertices.to(device=device, dtype=dtype)


def _as_face_tensor(faces, device):
    if isinstance(faces, np.ndarray):
        if not np.issubdtype(faces.dtype, np.integer):
            raise MeshError(f"faces must be an integer array, got dtype {faces.dtype}")
        faces = torch.from_numpy(np.ascontiguousarray(faces))
    elif not isinstance(faces, torch.Tensor):
        raise TypeError(f"faces must be a torch.Tensor or numpy array, got {type(faces).__name__}")
    if faces.layout != torch.strided:
        raise TypeError(f"faces must be a dense tensor, got layout {faces.layout} (use .to_dense())")
    if faces.dtype.is_floating_point or faces.dtype.is_complex or faces.dtype == torch.bool:
        raise MeshError(f"faces must be an integer tensor, got {faces.dtype}")
    if faces.device.type == "meta":
        raise MeshError(_META)
    return faces.to(device=device, dtype=torch.long)


def _available_device(device):
    """``device`` as a torch.device, or a ValueError naming why this torch cannot use it."""
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"device must be a torch device such as 'cpu' or 'cuda:0', got {device!r} ({error})") from None
    if device.type == "meta":
        raise MeshError(_META)
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"device {str(device)!r} asked for, but this torch has no CUDA device "
                             "(torch.cuda.is_available() is False): use device='cpu'")
        if device.index is not None and device.index >= count:
            raise ValueError(f"device {str(device)!r} asked for, but only {count} CUDA device(s) exist")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError("device 'mps' asked for, but MPS is not available here: use device='cpu'")
    return device


#: STL corners closer than this fraction of the bounding-box diagonal are one vertex: relative,
#: so that a mesh in small units (edges of 1e-9) keeps its triangles.
STL_MERGE_TOLERANCE = 1e-10


def _read_with_trimesh(path, kind):
    """(vertices, faces) as trimesh reads them (``process=False``: as written).

    trimesh raises whatever its parser meets (KeyError, ValueError, struct.error …) on a
    malformed file; they come out as one MeshError naming the file.
    """
    import trimesh

    try:
        loaded = trimesh.load(str(path), file_type=kind, process=False, force="mesh")
        vertices, faces = np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces)
    except MemoryError:
        raise
    except KeyError as error:
        raise MeshError(f"{path}: not a readable {kind.upper()} mesh: no {error} property or element "
                        "(vertices need x, y and z; faces vertex_indices)") from None
    except Exception as error:  # noqa: BLE001 - any parser failure on a malformed file
        raise MeshError(f"{path}: not a readable {kind.upper()} mesh ({type(error).__name__}: {error})") from None
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or (len(faces) and faces.shape[1] != 3):
        raise MeshError(f"{path}: not a triangle mesh ({kind.upper()} with vertices {vertices.shape}, faces {faces.shape})")
    return vertices, faces


def _read_stl(path):
    """STL triangles with coincident corners merged: (vertices, faces, notes).

    Corners are one vertex when they agree to :data:`STL_MERGE_TOLERANCE` times the bounding-box
    diagonal (snapped to that grid), in the order of their first appearance.
    """
    corners, faces = _read_with_trimesh(path, "stl")
    if len(corners) == 0:
        return corners, faces.reshape(0, 3), ()
    low, high = corners.min(0), corners.max(0)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        return corners, faces, ()  # validation names the NaN/inf corners
    step = STL_MERGE_TOLERANCE * max(float(np.linalg.norm(high - low)), np.finfo(np.float64).tiny)
    cells = np.round((corners - low) / step)
    _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    vertices = corners[first[order]]
    faces = rank[inverse.reshape(-1)][faces]
    notes = ()
    if len(vertices) < len(corners):
        notes = (f"STL has no shared vertices: merged its {len(corners)} triangle corners into {len(vertices)} vertices",)
    return vertices, faces, notes


class TriMesh:
    """A triangle mesh with cached geometry.

    Parameters
    ----------
    vertices : (|V|, 3) float32 or float64 tensor or numpy array
        Vertex positions. Autograd through them is kept: geometry computed from a
        mesh whose vertices require grad is differentiable.
    faces : (|F|, 3) integer tensor or numpy array
        Vertex indices of each triangle, counter-clockwise (normals by the right-hand
        rule). Stored as ``torch.long`` on the vertices' device.
    validate : bool, default True
        Run :func:`torchflow.validation.check_mesh`: raises :class:`MeshError` on broken
        input (shapes, dtypes, NaN/inf, out-of-range or repeated indices, zero-area
        faces, non-manifold edges, inconsistent orientation) and warns on pinch
        vertices and fold-overs.
    dtype, device : optional
        Convert the vertices on construction.

    Notes
    -----
    Vertices that no face references are kept (indices are never changed behind your
    back); they have zero vertex area, and the flow leaves them where they are.
    ``repair(remove_unreferenced=True)`` drops them explicitly.

    A mesh pickles without its cache (``torch.save(mesh, path)``). ``torch.load``'s default
    ``weights_only=True`` reads it back inside
    ``torch.serialization.safe_globals([torchflow.TriMesh])``; ``weights_only=False`` also
    works, for files you trust.
    """

    #: What loading changed, in plain words (STL corners merged); see :meth:`load`.
    load_notes = ()

    def __init__(self, vertices, faces, *, validate=True, dtype=None, device=None):
        if dtype is not None and dtype not in _FLOAT_DTYPES:
            raise MeshError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if device is not None:
            device = _available_device(device)
        self.vertices = _as_vertex_tensor(vertices, dtype, device)
        self.faces = _as_face_tensor(faces, self.vertices.device)
        #: Everything computed for this mesh and kept with it (:class:`~torchflow.mesh_cache.MeshCache`).
        self.cache = MeshCache()
        if validate:
            # The edge table validation builds is the one the mesh keeps (see edge_topology),
            # and so is its float64 face geometry where it is the mesh's own (same positions,
            # same formulas; not where autograd must reach the positions through it), the hat
            # gradients included: from the corners validation gathered, not a second gather.
            topo, geometry = checked_mesh(self.vertices, self.faces)
            self.cache.put("edge_topology", topo)
            if self.vertices.dtype == torch.float64 and not self.vertices.requires_grad:
                from .operators.gradient import hat_gradients_from_edges

                self.cache.put("_face_cross", geometry.cross)
                self.cache.put("face_areas", geometry.areas)
                self.cache.put("face_normals", geometry.normals)
                self.cache.put("hat_gradients", hat_gradients_from_edges(geometry.from_last, geometry.to_second, geometry.cross))

    def __getstate__(self):
        # The cache is rebuilt on demand: it may hold what cannot be pickled (a sparse
        # factorisation), and it would decide which classes a weights_only load must allow.
        return {key: value for key, value in self.__dict__.items() if key != "cache"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self.cache = MeshCache()

    # ------------------------------------------------------------------ construction
    @classmethod
    def load(cls, path, *, validate=True, dtype=torch.float64, device=None):
        """Read an OBJ, OFF, PLY or STL file through trimesh.

        OBJ, OFF and PLY vertices are kept exactly as written (never merged, dropped
        or reordered): OBJ and OFF files are parsed here (trimesh would drop
        unreferenced vertices even with ``process=False``), PLY goes through
        ``trimesh.load(process=False)``. STL has no connectivity (each triangle stores
        its own three corners), so its coincident corners are merged into shared
        vertices by trimesh; ``mesh.load_notes`` says how many (plain-words strings,
        empty for the other formats).

        Raises
        ------
        FileNotFoundError, IsADirectoryError
            No file at ``path``.
        MeshError
            Unsupported suffix, no triangles, a face with fewer than 3 corners, an index
            out of range (named as the file writes it, with its line), or a mesh that
            fails :func:`~torchflow.validation.check_mesh`.
        """
        path = Path(path)
        if path.is_dir():
            raise IsADirectoryError(f"{path} is a folder, not a mesh file")
        if not path.is_file():
            raise FileNotFoundError(f"mesh file not found: {path}")
        suffix = path.suffix.lower()
        notes = ()
        if suffix == ".obj":
            vertices, faces = _read_obj(path)
        elif suffix == ".off":
            vertices, faces = _read_off(path)
        elif suffix == ".ply":
            vertices, faces = _read_with_trimesh(path, "ply")
        elif suffix == ".stl":
            vertices, faces, notes = _read_stl(path)
        else:
            raise MeshError(f"unsupported mesh format {suffix!r} (use .obj, .off, .ply or .stl): {path}")
        if len(faces) == 0:
            raise MeshError(f"no triangles in {path}")
        mesh = cls(vertices, faces, validate=validate, dtype=dtype, device=device)
        mesh.load_notes = notes
        return mesh

    @classmethod
    def from_trimesh(cls, mesh, *, validate=True, dtype=torch.float64, device=None):
        """Build from a ``trimesh.Trimesh`` (its vertex order and faces kept as they are)."""
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces), validate=validate, dtype=dtype, device=device)

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` with the same vertices and faces (``process=False``)."""
        import trimesh

        return trimesh.Trimesh(
            self.vertices.detach().cpu().numpy(), self.faces.cpu().numpy(), process=False
        )

    def to(self, device=None, dtype=None):
        """A copy on another device and/or float dtype (no re-validation)."""
        if dtype is not None and dtype not in _FLOAT_DTYPES:
            raise MeshError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        if device is not None:
            device = _available_device(device)
        return TriMesh(self.vertices.to(device=device, dtype=dtype), self.faces.to(device=device), validate=False)

    def with_vertices(self, vertices):
        """The same connectivity with new positions (e.g. a deformed or grad-tracking copy)."""
        vertices = _as_vertex_tensor(vertices, None, self.device)
        if vertices.shape != self.vertices.shape:
            raise MeshError(f"vertices must have shape {tuple(self.vertices.shape)}, got {tuple(vertices.shape)}")
        return TriMesh(vertices, self.faces, validate=False)

    def repair(self, *, drop_degenerate=True, remove_unreferenced=True, merge_duplicates=False):
        """Return ``(repaired_mesh, report)``; see :func:`torchflow.validation.repair_mesh`."""
        vertices, faces, report = repair_mesh(
            self.vertices,
            self.faces,
            drop_degenerate=drop_degenerate,
            remove_unreferenced=remove_unreferenced,
            merge_duplicates=merge_duplicates,
        )
        return TriMesh(vertices, faces, validate=True), report

    # ------------------------------------------------------------------ basic facts
    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[0]

    @property
    def n_faces(self) -> int:
        return self.faces.shape[0]

    @property
    def device(self):
        return self.vertices.device

    @property
    def dtype(self):
        return self.vertices.dtype

    def __repr__(self):
        return f"TriMesh(n_vertices={self.n_vertices}, n_faces={self.n_faces}, dtype={self.dtype}, device={self.device})"

    # ------------------------------------------------------------------ geometry
    @property
    def face_corners(self):
        """(|F|, 3, 3): positions of the three corners of each face."""
        return gather_rows(self.vertices, self.faces)

    @derived
    def _face_cross(self):
        p = self.face_corners
        return torch.linalg.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])

    @derived
    def face_areas(self):
        """(|F|,): triangle areas A_F."""
        return 0.5 * torch.linalg.vector_norm(self._face_cross, dim=1)

    @derived
    def face_normals(self):
        """(|F|, 3): unit normals N, oriented by the counter-clockwise corner order."""
        return self._face_cross / (2.0 * self.face_areas).unsqueeze(1)

    @derived
    def hat_gradients(self):
        """(|F|, 3, 3): gradient ∇φ_a of each corner's hat function on each face, [f, a, coordinate]."""
        from .operators.gradient import hat_gradients

        return hat_gradients(self.vertices, self.faces, face_cross=self._face_cross)

    @derived
    def face_centroids(self):
        """(|F|, 3): centroids of the faces."""
        return self.face_corners.mean(dim=1)

    @derived
    def vertex_areas(self):
        """(|V|,): barycentric vertex areas A_V(i) = (1/3) Σ_{f ∋ i} A_F(f) (0 if unreferenced)."""
        third = self.face_areas / 3.0
        areas = torch.zeros(self.n_vertices, dtype=self.dtype, device=self.device)
        # A corner column at a time: no (|F|, 3) copy of the thirds (at 2.6M vertices 119
        # against 277 ms). Out of place, so that it stays differentiable in the positions.
        for column in self.faces.unbind(1):
            areas = areas.index_add(0, column, third)
        return areas

    @derived
    def total_area(self):
        """Scalar tensor: A_M = Σ_f A_F(f)."""
        return self.face_areas.sum()

    @derived
    def characteristic_length(self) -> float:
        """r_M = sqrt(A_M / 4π), the radius of the sphere with the mesh's area (a float)."""
        return math.sqrt(float(self.total_area) / (4.0 * math.pi))

    @derived
    def bbox_diagonal(self) -> float:
        extent = self.vertices.detach().amax(0) - self.vertices.detach().amin(0)
        return float(torch.linalg.vector_norm(extent))

    @derived
    def edge_lengths(self):
        """(|E|,): lengths of the unique edges, in the order of :attr:`edges`."""
        e = self.edges
        ends = gather_rows(self.vertices, e)
        return torch.linalg.vector_norm(ends[:, 1] - ends[:, 0], dim=1)

    @derived
    def local_edge_lengths(self):
        """(|V|,): mean length of the edges at each vertex (0 for unreferenced vertices).

        Taken over the faces' edges, so each edge counts once per face it borders (the
        plain mean on closed manifold meshes): Σ_e c_e |e| / Σ_e c_e over the edges e at the
        vertex, c_e the number of faces of e.
        """
        edges = self.edges
        face_counts = self.edge_topology.edge_face_count
        vertices = self.vertices.detach()
        total = torch.zeros(self.n_vertices, dtype=self.dtype, device=self.device)
        count = torch.zeros_like(total)
        # By chunks of edges: the temporaries are a few MB, reused from chunk to chunk, where
        # whole-array ones at millions of vertices are fresh memory (a page fault per 4 KiB)
        # and add 0.4 GB to the peak of a flow, whose escape check reads this first.
        for start in range(0, len(edges), _EDGE_CHUNK):
            lower, upper = edges[start:start + _EDGE_CHUNK].t()
            weights = face_counts[start:start + _EDGE_CHUNK].to(self.dtype)
            lengths = torch.linalg.vector_norm(vertices.index_select(0, upper) - vertices.index_select(0, lower), dim=1)
            weighted = lengths.mul_(weights)
            for ends in (lower, upper):
                total.index_add_(0, ends, weighted)
                count.index_add_(0, ends, weights)
        return total / count.clamp_min(1)

    @derived
    def mean_edge_length(self) -> float:
        return float(self.edge_lengths.detach().mean())

    # ------------------------------------------------------------------ topology
    @derived
    def edge_topology(self):
        """The edge tables (:class:`torchflow.topology.EdgeTopology`): edges, face edges, counts."""
        return topology.edge_topology(self.faces)

    @property
    def edges(self):
        """(|E|, 2) long: unique undirected edges, ``edges[:, 0] < edges[:, 1]``."""
        return self.edge_topology.edges

    @property
    def face_edges(self):
        """(|F|, 3) long: edge index of the half-edge ``faces[f, a] → faces[f, (a+1) % 3]``."""
        return self.edge_topology.face_edges

    @derived
    def face_adjacency(self):
        """(P, 2) long: pairs of faces that share an edge."""
        return topology.face_adjacency(self.faces, topology=self.edge_topology)

    @derived
    def boundary_edges(self):
        """(B, 2) long: edges used by one face only, oriented as in that face."""
        return topology.boundary_edges(self.faces, topology=self.edge_topology)

    @derived
    def boundary_loops(self):
        """list of 1-D long tensors: the boundary loops' vertices in order."""
        return topology.boundary_loops(self.faces, topology=self.edge_topology)

    @property
    def is_closed(self) -> bool:
        """True when every edge has two faces (no boundary)."""
        return self.boundary_edges.shape[0] == 0

    @derived
    def euler_characteristic(self) -> int:
        """χ = V_referenced − E + F."""
        return topology.euler_characteristic(self.faces, self.n_vertices, topology=self.edge_topology)

    @derived
    def _components(self):
        return topology.connected_components(self.faces, self.n_vertices, topology=self.edge_topology)

    @property
    def n_components(self) -> int:
        """Number of vertex-connected components."""
        return self._components[0]

    @property
    def component_labels(self):
        """(|V|,) long: component id of each vertex."""
        return self._components[1]

    @property
    def genus(self) -> int:
        """(2·components − χ − boundary loops) / 2, meaningful for manifold meshes."""
        return (2 * self.n_components - self.euler_characteristic - len(self.boundary_loops)) // 2


#: Lines of the plain OBJ layout that :func:`_read_obj_plain` reads in one pass over the bytes.
_OBJ_VERTEX = re.compile(rb"^v[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.M)
_OBJ_TRIANGLE = re.compile(rb"^f[ \t]+(\d+)(?:/\S*)?[ \t]+(\d+)(?:/\S*)?[ \t]+(\d+)(?:/\S*)?[ \t\r]*$", re.M)
_OBJ_ANY_VERTEX = re.compile(rb"^\s*v\s", re.M)
_OBJ_ANY_FACE = re.compile(rb"^\s*f\s", re.M)


def _coordinates(tokens):
    """[x, y, z] of a vertex line's first three tokens; ValueError when there are fewer or they are not numbers."""
    if len(tokens) < 3:
        raise ValueError(f"a vertex needs 3 coordinates, got {len(tokens)}")
    return [float(x) for x in tokens]


def _index(token):
    """A face corner's index; ValueError for text or for a value no mesh could reach (beyond int64)."""
    value = int(token)
    if abs(value) >= 2**62:
        raise ValueError(f"vertex index {token} is out of range")
    return value


def _read_obj(path):
    """(vertices, faces) of an OBJ file: the plain layout vectorised, anything else line by line."""
    plain = _read_obj_plain(path)
    return plain if plain is not None else _read_obj_lines(path)


def _read_obj_plain(path):
    """Files whose every ``v`` line starts with three numbers and every ``f`` line is a triangle of
    positive indices in range; None for any other file, which the line reader then reads (and
    names its problems, with their lines)."""
    data = path.read_bytes()
    vertex_rows = _OBJ_VERTEX.findall(data)
    face_rows = _OBJ_TRIANGLE.findall(data)
    if len(vertex_rows) != len(_OBJ_ANY_VERTEX.findall(data)) or len(face_rows) != len(_OBJ_ANY_FACE.findall(data)):
        return None
    try:
        vertices = np.array(vertex_rows, dtype="S").astype(np.float64).reshape(-1, 3)
        faces = np.array(face_rows, dtype="S").astype(np.int64).reshape(-1, 3) - 1
    except (ValueError, OverflowError):
        return None
    if len(faces) and not (faces.min() >= 0 and faces.max() < len(vertices)):
        return None
    return vertices, faces


def _read_obj_lines(path):
    vertices, faces, written, face_lines = [], [], [], []
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line_number, line in enumerate(handle, 1):
            parts = line.split()
            if not parts:
                continue
            try:
                if parts[0] == "v":
                    vertices.append(_coordinates(parts[1:4]))
                elif parts[0] == "f":
                    corners = [_index(p.split("/")[0]) for p in parts[1:]]
            except ValueError as error:
                raise MeshError(f"{path}:{line_number}: {error}") from None
            if parts[0] == "f":
                if len(corners) < 3:
                    raise MeshError(f"{path}:{line_number}: a face needs at least 3 corners, got {len(corners)}")
                # OBJ indices are 1-based, negative ones count back from the last vertex read.
                # 0 is never valid; -1 keeps it out of range for the check below.
                converted = [c - 1 if c > 0 else len(vertices) + c if c < 0 else -1 for c in corners]
                for i in range(1, len(corners) - 1):
                    faces.append([converted[0], converted[i], converted[i + 1]])
                    written.append([corners[0], corners[i], corners[i + 1]])
                    face_lines.append(line_number)
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    _check_file_indices(path, faces, written, face_lines, len(vertices), "OBJ indices are 1-based; negative ones count back from the last vertex read")
    return vertices, faces


def _read_off(path):
    """(vertices, faces) of an OFF file: the plain layout vectorised, anything else line by line."""
    plain = _read_off_plain(path)
    return plain if plain is not None else _read_off_lines(path)


def _read_off_plain(path):
    """Files in the plain layout: an ``OFF`` header with the counts, no comments or blank lines,
    ``x y z`` per vertex line, ``3 a b c`` per face line, indices in range. None for any other
    file, which the line reader then reads (and names its problems, with their lines)."""
    data = path.read_bytes()
    # skiprows counts blank lines, which the line reader drops: files with any go to it.
    if b"#" in data or re.match(rb"[ \t\r]*\n", data) or re.search(rb"\n[ \t\r]*\n", data):
        return None
    header = data.split(b"\n", 2)
    first = header[0].split()
    if not first or first[0] != b"OFF":
        return None
    counts, skipped = (first[1:], 1) if len(first) > 1 else (header[1].split() if len(header) > 1 else [], 2)
    try:
        n_vertices, n_faces = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        return None
    # Without blank lines every line is a row: a short file goes to the line reader (which says so).
    if data.count(b"\n") + (not data.endswith(b"\n")) < skipped + n_vertices + n_faces:
        return None
    try:
        body = io.BytesIO(data)
        vertices = np.loadtxt(body, dtype=np.float64, skiprows=skipped, max_rows=n_vertices, ndmin=2)
        body.seek(0)
        faces = np.loadtxt(body, dtype=np.int64, skiprows=skipped + n_vertices, max_rows=n_faces, ndmin=2)
    except (IndexError, ValueError):
        return None
    if vertices.shape != (n_vertices, 3) or faces.shape != (n_faces, 4) or n_faces == 0 or not (faces[:, 0] == 3).all():
        return None
    faces = np.ascontiguousarray(faces[:, 1:])
    if not (faces.min() >= 0 and faces.max() < n_vertices):
        return None
    return vertices, faces


def _read_off_lines(path):
    with open(path, encoding="utf-8", errors="replace") as handle:
        rows = [(number, line.split("#")[0].split()) for number, line in enumerate(handle, 1)]
    rows = [(number, tokens) for number, tokens in rows if tokens]
    if not rows:
        raise MeshError(f"{path}: empty file, not an OFF mesh")
    header = rows[0][1]
    if not header[0].endswith("OFF"):
        raise MeshError(f"{path}: not an OFF file (header {header[0]!r})")
    if len(header) > 1:
        counts, body = header[1:], rows[1:]
    elif len(rows) > 1:
        counts, body = rows[1][1], rows[2:]
    else:
        raise MeshError(f"{path}: the OFF header has no vertex and face counts")
    try:
        n_vertices, n_faces = int(counts[0]), int(counts[1])
    except (IndexError, ValueError):
        raise MeshError(f"{path}: the OFF counts line must start with the vertex and face counts, got {' '.join(counts)!r}") from None
    if n_vertices < 0 or n_faces < 0:
        raise MeshError(f"{path}: the OFF header announces {n_vertices} vertices and {n_faces} faces; counts cannot be negative")
    if len(body) < n_vertices + n_faces:
        raise MeshError(f"{path}: header announces {n_vertices} vertices and {n_faces} faces, file is shorter")
    vertices = []
    for line_number, row in body[:n_vertices]:
        try:
            vertices.append(_coordinates(row[:3]))
        except ValueError as error:
            raise MeshError(f"{path}:{line_number}: {error}") from None
    vertices = np.asarray(vertices, dtype=np.float64)
    faces, face_lines = [], []
    for line_number, row in body[n_vertices : n_vertices + n_faces]:
        try:
            k = int(row[0])
            corners = [_index(x) for x in row[1 : 1 + k]]
        except ValueError as error:
            raise MeshError(f"{path}:{line_number}: {error}") from None
        if k < 3 or len(corners) < k:
            raise MeshError(f"{path}:{line_number}: a face needs at least 3 corners, got {min(k, len(corners))}")
        for i in range(1, k - 1):
            faces.append([corners[0], corners[i], corners[i + 1]])
            face_lines.append(line_number)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    _check_file_indices(path, faces, faces, face_lines, n_vertices, "OFF indices run from 0 to |V| - 1")
    return vertices.reshape(-1, 3), faces


def _check_file_indices(path, faces, written, face_lines, n_vertices, convention):
    """Name an out-of-range corner as the file writes it (OBJ: 1-based or relative), with its line."""
    outside = (faces < 0) | (faces >= n_vertices)
    if not outside.any():
        return
    bad = np.flatnonzero(outside.any(axis=1))
    face, corner = bad[0], int(np.argmax(outside[bad[0]]))
    raise MeshError(
        f"{path}:{face_lines[face]}: vertex index {written[face][corner]} is out of range: the file has "
        f"{n_vertices} vertices ({convention}); {len(bad)} triangle(s) affected"
    )
