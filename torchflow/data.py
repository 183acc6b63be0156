"""Datasets of meshes: each mesh built once, with what the flow layer needs computed on it.

:class:`MeshDataset` turns mesh files, :class:`~torchflow.TriMesh` objects or
``(vertices, faces)`` pairs into a ``torch.utils.data.Dataset`` of meshes whose per-mesh
cache (face geometry, hat gradients, D_v's sparsity pattern, optionally Laplace–Beltrami
eigenpairs) is filled on first access and kept: the dataset keeps its meshes alive, so a
training loop pays that cost once per mesh, not once per step. With ``cache_dir``, parsed
files are kept on disk too (the idea of DiffusionNet's ``op_cache_dir``), so that a later
process, or a DataLoader worker, reads arrays instead of parsing the file.
:func:`collate` batches meshes of different sizes as lists, the form
:func:`torchflow.nn.functional.flow` and :class:`torchflow.nn.MLPField` take.
"""
import hashlib
import os
import warnings
from collections.abc import Mapping, Sequence
from contextlib import suppress
from pathlib import Path

import numpy as np
import torch

from ._checked_archive import read_checked, write_checked
from .fields.spectral import CacheWarning, laplace_beltrami_eigenpairs, mesh_hash
from .mesh import TriMesh
from .operators import CovariantDerivative

__all__ = ["MeshDataset", "collate"]

#: The arrays of a parsed-mesh cache file (besides its key and checksum): the file's positions
#: and faces as written, what loading noted (STL corners merged), and their
#: :func:`~torchflow.fields.spectral.mesh_hash`.
_ARRAYS = ("vertices", "faces", "notes", "mesh_hash")


def _read_entry(path, key):
    """(vertices (|V|, 3) float64, faces (|F|, 3) int64, notes) of a cache file, or a str saying what is wrong."""
    found = read_checked(path, key, _ARRAYS, foreign="another file's mesh")
    if isinstance(found, str):
        return found
    vertices, faces, notes = found["vertices"], found["faces"], found["notes"]
    if (vertices.dtype != np.float64 or vertices.ndim != 2 or vertices.shape[1:] != (3,) or faces.dtype != np.int64
            or faces.ndim != 2 or faces.shape[1:] != (3,) or notes.ndim != 1 or notes.dtype.kind != "U"):
        return (f"holds arrays of the wrong shape or dtype (vertices {vertices.dtype} {vertices.shape}, faces "
                f"{faces.dtype} {faces.shape}, notes {notes.dtype} {notes.shape})")
    return vertices, faces, tuple(str(note) for note in notes)


def _source_kind(index, source):
    """``"file"``, ``"mesh"`` or ``"pair"``; a TypeError naming the source otherwise."""
    if isinstance(source, (str, os.PathLike)):
        return "file"
    if isinstance(source, TriMesh):
        return "mesh"
    if isinstance(source, (tuple, list)) and len(source) == 2:
        for name, part in zip(("vertices", "faces"), source):
            if not isinstance(part, (torch.Tensor, np.ndarray)):
                raise TypeError(f"sources[{index}]: a (vertices, faces) pair needs tensors or numpy arrays, "
                                f"got {name} of type {type(part).__name__}")
        return "pair"
    raise TypeError(f"sources[{index}] must be a mesh file path, a torchflow.TriMesh or a (vertices, faces) pair, "
                    f"got {type(source).__name__}")


class MeshDataset(torch.utils.data.Dataset):
    """Meshes from files, TriMesh objects or (vertices, faces) pairs, each prepared once for the flow layer.

    ``dataset[i]`` is a :class:`~torchflow.TriMesh` whose cache already holds its face areas,
    normals and centroids, its hat gradients (|F|, 3, 3), the sparsity pattern of D_v
    (:meth:`torchflow.CovariantDerivative.of`) and, with ``eigenpairs=k``, its first k + 1
    Laplace–Beltrami eigenpairs (the constant one and k others, as
    :func:`~torchflow.fields.spectral.laplace_beltrami_eigenpairs` ``(mesh, k)`` returns
    them). Each item is built on first access and kept with the dataset, so repeated
    accesses return the same object and its cache is paid once per process.

    Parameters
    ----------
    sources : sequence
        Each a mesh file path (str or path-like; OBJ, OFF, PLY or STL, read by
        :meth:`TriMesh.load <torchflow.TriMesh.load>`), a :class:`~torchflow.TriMesh` (used
        as it is when it has ``dtype``, else converted without re-validation), or a
        ``(vertices (|V|, 3), faces (|F|, 3))`` pair of tensors or numpy arrays.
    cache_dir : str or Path, optional
        Keep parsed files on disk in this folder (created if missing): one ``.npz`` per file,
        keyed by its absolute path, size and modification time, holding the vertices and
        faces as written, the mesh hash and a checksum, written atomically. A later
        dataset over the same files (another process, a DataLoader worker) reads the arrays
        instead of parsing; an edited file has a new key and is parsed again, its old
        entry removed. An entry that cannot be read, fails its checksum or holds another
        key is parsed again and replaced, with a :class:`~torchflow.fields.spectral.CacheWarning`;
        a folder that cannot be created or written is not used by this dataset after one
        such warning. The eigenpairs are kept in the same folder by
        :func:`~torchflow.fields.spectral.laplace_beltrami_eigenpairs`.
    eigenpairs : int, default 0
        k ≥ 0: compute the first k non-constant eigenpairs on each item (0: none).
    dtype : torch.float32 or torch.float64, default torch.float64
        The items' dtype.
    validate : bool, default True
        Validate each mesh built from a file or a pair (:func:`torchflow.validation.check_mesh`),
        on every build, cached or not: the disk cache saves the parsing only.

    Raises
    ------
    TypeError
        A source of another type; ``eigenpairs`` not an int.
    ValueError
        ``eigenpairs`` negative; ``dtype`` not float32 or float64.
    FileNotFoundError
        A file source that does not exist (named).

    Notes
    -----
    Items are picklable, and so is the dataset (without its built meshes, which a worker
    builds again, from the disk cache where there is one). Concurrent writers of the
    disk cache race only through atomic renames of complete files. A mesh pickles
    without its cache, so meshes a DataLoader worker (``num_workers > 0``) sends back
    arrive without their precomputation: in-process loading (``num_workers=0``) keeps
    it, workers pay off where reading the files dominates.
    """

    def __init__(self, sources, *, cache_dir=None, eigenpairs=0, dtype=torch.float64, validate=True):
        if isinstance(sources, (str, os.PathLike, TriMesh)) or not isinstance(sources, Sequence):
            raise TypeError(f"sources must be a sequence (list, tuple) of mesh sources, got {type(sources).__name__}")
        if isinstance(eigenpairs, bool) or not isinstance(eigenpairs, (int, np.integer)):
            raise TypeError(f"eigenpairs must be an int, got {type(eigenpairs).__name__}")
        if eigenpairs < 0:
            raise ValueError(f"eigenpairs must be 0 (none) or a positive number of eigenpairs, got {eigenpairs}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        self._sources = []
        for index, source in enumerate(sources):
            kind = _source_kind(index, source)
            if kind == "file":
                source = Path(source)
                if not source.is_file():
                    raise FileNotFoundError(f"sources[{index}]: mesh file not found: {source}")
            self._sources.append((kind, source))
        self.cache_dir = None if cache_dir is None else Path(cache_dir)
        self.eigenpairs = int(eigenpairs)
        self.dtype = dtype
        self.validate = validate
        self._items = {}
        self._faults = []

    def __len__(self):
        return len(self._sources)

    def __getitem__(self, index):
        """The prepared mesh ``index`` (negative indices count from the end); built on first access."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"a MeshDataset is indexed by an int, got {type(index).__name__}")
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for a MeshDataset of {len(self)} meshes")
        index = int(index) % len(self)
        if index not in self._items:
            # Cache faults are collected while building and warned here, at the caller's line.
            self._faults = []
            try:
                self._items[index] = self._prepared(self._built(index))
            finally:
                faults, self._faults = self._faults, []
                for fault in faults:
                    warnings.warn(fault, CacheWarning, stacklevel=2)
        return self._items[index]

    def __getstate__(self):
        # Built meshes would cross without their caches anyway (TriMesh pickles without it):
        # the receiving process builds its own.
        return {key: value for key, value in self.__dict__.items() if key not in ("_items", "_faults")}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._items = {}
        self._faults = []

    def __repr__(self):
        return (f"MeshDataset({len(self)} meshes, cache_dir={self.cache_dir}, eigenpairs={self.eigenpairs}, "
                f"dtype={self.dtype})")

    # ------------------------------------------------------------------ building
    def _built(self, index):
        kind, source = self._sources[index]
        if kind == "mesh":
            return source if source.dtype == self.dtype else source.to(dtype=self.dtype)
        if kind == "pair":
            return TriMesh(*source, validate=self.validate, dtype=self.dtype)
        return self._from_file(source)

    def _prepared(self, mesh):
        """``mesh`` with the layer's per-mesh quantities computed into its cache."""
        for name in ("face_areas", "face_normals", "face_centroids", "hat_gradients"):
            getattr(mesh, name)  # a derived property: computed into mesh.cache on first access
        CovariantDerivative.of(mesh)
        if self.eigenpairs:
            laplace_beltrami_eigenpairs(mesh, self.eigenpairs, cache_dir=self._folder())
        return mesh

    def _folder(self):
        """The cache folder, created if missing; None without one or once it proved unusable."""
        if self.cache_dir is not None:
            try:
                self.cache_dir.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                self._give_up_cache(error)
        return self.cache_dir

    def _give_up_cache(self, error):
        folder = self.cache_dir
        reason = "it is a file, not a folder" if folder.exists() and not folder.is_dir() else (
            error.strerror or str(error))
        self.cache_dir = None
        self._faults.append(f"the mesh cache {folder} cannot be written ({reason}): the meshes are read without it")

    def _from_file(self, path):
        """The mesh of a file: its arrays from the disk cache, or parsed (and then cached)."""
        try:
            status = path.stat()
        except FileNotFoundError:
            raise FileNotFoundError(f"mesh file not found: {path}") from None
        absolute = path.resolve()
        key = f"{absolute}|{status.st_size}|{status.st_mtime_ns}"
        folder = self._folder()
        entry = fault = None
        if folder is not None:
            stem = f"mesh-{hashlib.sha256(str(absolute).encode()).hexdigest()[:24]}"
            entry = folder / f"{stem}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz"
            if entry.is_file():
                found = _read_entry(entry, key)
                if not isinstance(found, str):
                    vertices, faces, notes = found
                    mesh = TriMesh(vertices, faces, validate=self.validate, dtype=self.dtype)
                    mesh.load_notes = notes
                    return mesh
                fault = found
        # Parsed as written (float64, unvalidated), so the entry holds the file's own numbers
        # whatever this dataset's dtype; validated below as TriMesh.load would.
        raw = TriMesh.load(path, validate=False, dtype=torch.float64)
        mesh = TriMesh(raw.vertices, raw.faces, validate=self.validate, dtype=self.dtype)
        mesh.load_notes = raw.load_notes
        if entry is not None:
            self._write_entry(entry, stem, key, raw, fault)
        return mesh

    def _write_entry(self, entry, stem, key, raw, fault):
        vertices = raw.vertices.numpy()
        faces = raw.faces.numpy()
        notes = np.array(raw.load_notes, dtype=str).reshape(-1)
        digest = mesh_hash(raw)
        try:
            write_checked(entry, key, {"vertices": vertices, "faces": faces, "notes": notes,
                                       "mesh_hash": np.array(digest)})
        except OSError as error:
            self._give_up_cache(error)
            return
        # Entries of earlier versions of this file: never read again.
        for stale in entry.parent.glob(f"{stem}-*.npz"):
            if stale != entry:
                with suppress(OSError):
                    stale.unlink()
        if fault is not None:
            self._faults.append(f"mesh cache file {entry} {fault}; parsed {key.split('|')[0]} again and replaced it")


def collate(batch):
    """A DataLoader ``collate_fn`` that keeps meshes of different sizes as a list.

    Parameters
    ----------
    batch : list
        The items of one batch: all meshes, all tuples (e.g. ``(mesh, features (|V|, c),
        target (n, |V|, 3))``) of one length, or all dicts with the same keys.

    Returns
    -------
    list, tuple of lists or dict of lists
        Meshes (or any other items): the list itself. Tuples: a tuple (of the items' own
        type, for named tuples) holding one list per field. Dicts: one list per key.
        Tensors stay lists too, never stacked, even where their shapes agree: per-mesh
        tensors have per-mesh sizes, and :func:`torchflow.nn.functional.flow` and
        :class:`torchflow.nn.MLPField` take lists; ``torch.stack`` a field where a batch
        dimension is wanted.

    Raises
    ------
    ValueError
        Tuples of different lengths or dicts with different keys in one batch.
    """
    batch = list(batch)
    if not batch:
        return batch
    first = batch[0]
    if isinstance(first, tuple):
        lengths = {len(item) if isinstance(item, tuple) else None for item in batch}
        if lengths != {len(first)}:
            raise ValueError("collate: the items of a batch must be tuples of one length, "
                             f"got lengths {sorted(map(str, lengths))}")
        fields = [list(field) for field in zip(*batch)]
        return type(first)(*fields) if hasattr(first, "_fields") else tuple(fields)
    if isinstance(first, Mapping):
        keys = list(first)
        for item in batch:
            if not isinstance(item, Mapping) or set(item) != set(keys):
                found = sorted(item) if isinstance(item, Mapping) else type(item).__name__
                raise ValueError(f"collate: the items of a batch must be dicts with the keys {keys}, got {found}")
        return {key: [item[key] for item in batch] for key in keys}
    return batch
