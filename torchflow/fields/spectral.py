"""Laplace–Beltrami eigenfunctions and the thesis's random test fields v_LB.

L φ_k = λ_k A_V φ_k with the cotangent Laplacian L and the lumped mass A_V, solved by
scipy's ``eigsh`` in shift-invert mode (a well-kept sparse eigensolver; this runs once
per mesh on the CPU and the result is cached on the mesh and moved to its device, and,
with ``cache_dir``, on disk between runs: 100 eigenpairs of a 2.6M-vertex mesh take
minutes).

    v_LB = β Σ_{k=1..K} (α_k grad φ_k + β_k J grad φ_k),   α_k, β_k ~ U(−0.5, 0.5),

normalized to unit area-weighted mean norm (the constant φ_0 is skipped: its gradient
vanishes).
"""
import hashlib
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from .._files import atomic_open
from ..operators import cotan_laplacian
from ..sparse import to_scipy
from .basic import gradient, normalize


def mesh_hash(mesh):
    """A hex digest of the mesh's vertex positions (as float64) and faces: the disk-cache key."""
    digest = hashlib.sha256()
    digest.update(mesh.vertices.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    digest.update(mesh.faces.to("cpu").contiguous().numpy().tobytes())
    return digest.hexdigest()[:24]


def _cache_files(cache_dir, key):
    """Eigenpair files of the mesh with this key, as (number of pairs, path)."""
    found = []
    for path in Path(cache_dir).glob(f"lb-eigenpairs-{key}-*.npz"):
        count = path.stem.rsplit("-", 1)[1]
        if count.isdigit():
            found.append((int(count), path))
    return sorted(found)


def _read_cached(cache_dir, key, count):
    for stored, path in _cache_files(cache_dir, key):
        if stored >= count:
            with np.load(path) as data:
                return data["values"], data["vectors"]
    return None


def _write_cached(cache_dir, key, values, vectors):
    """Write atomically: a temporary file in the same folder, then a rename."""
    folder = Path(cache_dir)
    folder.mkdir(parents=True, exist_ok=True)
    with atomic_open(folder / f"lb-eigenpairs-{key}-{len(values)}.npz", "wb") as stream:
        np.savez(stream, values=values, vectors=vectors)


def _solve_eigenpairs(mesh, count):
    """(values (count,), vectors (|V|, count)) as float64 numpy arrays, ascending."""
    mass = mesh.vertex_areas.detach().cpu().numpy()
    # Unreferenced vertices have no mass and no row: solve on the others, embed zeros.
    used = np.flatnonzero(mass > 0)
    L = to_scipy(cotan_laplacian(mesh))[used][:, used]
    M = scipy.sparse.diags(mass[used])
    # Shift slightly below 0 so the factorisation of L − σM is non-singular.
    sigma = -1e-8 * float(L.diagonal().max() / mass.max())
    # A fixed start vector makes the result reproducible (ARPACK starts at random).
    start = np.random.default_rng(0).uniform(-1.0, 1.0, size=used.size)
    values, used_vectors = scipy.sparse.linalg.eigsh(L, k=count, M=M, sigma=sigma, which="LM", v0=start)
    # Eigenvectors are defined up to sign: make each one's largest entry positive.
    largest = np.abs(used_vectors).argmax(0)
    used_vectors *= np.sign(used_vectors[largest, np.arange(count)])
    vectors = np.zeros((mesh.n_vertices, count))
    vectors[used] = used_vectors
    order = np.argsort(values)
    return values[order], vectors[:, order]


def laplace_beltrami_eigenpairs(mesh, k, *, cache_dir=None):
    """The k+1 smallest eigenpairs of L φ = λ A_V φ (the first is the constant).

    Parameters
    ----------
    mesh : TriMesh
    k : int
        Non-constant eigenpairs wanted, 1 ≤ k ≤ |V| − 2.
    cache_dir : str or Path, optional
        Also keep the eigenpairs on disk in this folder (created if missing), keyed by a
        hash of the vertices and faces (:func:`mesh_hash`): a later run on the same mesh
        reads them instead of solving. Off by default; files are written whole or not at all.

    Returns
    -------
    eigenvalues : (k+1,) tensor, ascending, eigenvalues[0] ≈ 0
    eigenvectors : (|V|, k+1) tensor, A_V-orthonormal
    Kept in ``mesh.cache`` (``"lb_eigenpairs"``): a second call with the same or a smaller k costs nothing.
    """
    if k < 1 or k + 1 >= mesh.n_vertices:
        raise ValueError(f"k must be between 1 and |V| - 2 = {mesh.n_vertices - 2}, got {k}")
    cached = mesh.cache.peek("lb_eigenpairs")
    if cached is None or cached[0].shape[0] < k + 1:
        key = None if cache_dir is None else mesh_hash(mesh)
        stored = None if key is None else _read_cached(cache_dir, key, k + 1)
        if stored is None:
            stored = _solve_eigenpairs(mesh, k + 1)
            if key is not None:
                _write_cached(cache_dir, key, *stored)
        values, vectors = stored
        cached = (
            torch.from_numpy(values).to(mesh.device, mesh.dtype),
            torch.from_numpy(vectors).to(mesh.device, mesh.dtype),
        )
        mesh.cache.put("lb_eigenpairs", cached)
    return cached[0][: k + 1], cached[1][:, : k + 1]


def eigenfunction_gradients(mesh, k, *, cache_dir=None):
    """(|F|, 3, k): grad φ_1 … grad φ_k, the gradients of the first k non-constant eigenfunctions."""
    _, vectors = laplace_beltrami_eigenpairs(mesh, k, cache_dir=cache_dir)
    return gradient(mesh, vectors[:, 1:])


def combine_eigenfunction_gradients(gradients, normals, alpha, beta):
    """Σ_k α_k grad φ_k + β_k N × grad φ_k: (|F|, 3, k), (|F|, 3), (k,), (k,) → (|F|, 3)."""
    return gradients @ alpha + torch.linalg.cross(normals, gradients @ beta, dim=1)


def lb_field(mesh, alpha, beta, *, normalized=True, cache_dir=None):
    """Σ_k α_k grad φ_k + β_k J grad φ_k over the first K non-constant eigenfunctions.

    Parameters
    ----------
    alpha, beta : (K,) tensors of the mesh's dtype and device (differentiable)
    normalized : bool
        Divide by the area-weighted mean norm.
    cache_dir : str or Path, optional
        Disk cache of the eigenpairs (see :func:`laplace_beltrami_eigenpairs`).

    Returns
    -------
    (|F|, 3) tensor.
    """
    for name, value in (("alpha", alpha), ("beta", beta)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a 1-D torch.Tensor, got {type(value).__name__}")
        if value.dtype != mesh.dtype:
            raise TypeError(f"{name} has dtype {value.dtype} but the mesh is {mesh.dtype}; convert one of them")
    if alpha.shape != beta.shape or alpha.ndim != 1:
        raise ValueError(f"alpha and beta must be 1-D of one length, got {tuple(alpha.shape)} and {tuple(beta.shape)}")
    gradients = eigenfunction_gradients(mesh, alpha.shape[0], cache_dir=cache_dir)
    v = combine_eigenfunction_gradients(gradients, mesh.face_normals, alpha, beta)
    return normalize(mesh, v)[0] if normalized else v


def random_lb_field(mesh, k=100, seed=0, *, cache_dir=None):
    """The thesis's random test field v_LB (normalized), reproducible from ``seed``.

    ``cache_dir``: keep the k + 1 eigenpairs on disk between runs (see
    :func:`laplace_beltrami_eigenpairs`).

    Returns
    -------
    (|F|, 3) tensor on the mesh's device and dtype.
    """
    generator = np.random.default_rng(seed)
    alpha = torch.from_numpy(generator.uniform(-0.5, 0.5, size=k))
    beta = torch.from_numpy(generator.uniform(-0.5, 0.5, size=k))
    return lb_field(mesh, alpha.to(mesh.device, mesh.dtype), beta.to(mesh.device, mesh.dtype), cache_dir=cache_dir)
