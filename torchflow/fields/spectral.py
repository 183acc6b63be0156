"""Laplace–Beltrami eigenfunctions and the thesis's random test fields v_LB.

L φ_k = λ_k A_V φ_k with the cotangent Laplacian L and the lumped mass A_V, solved by
scipy's ``eigsh`` in shift-invert mode (a well-kept sparse eigensolver; this runs once
per mesh on the CPU and the result is cached on the mesh and moved to its device, and,
with ``cache_dir``, on disk between runs: 100 eigenpairs of a 2.6M-vertex mesh take
minutes). A disk entry is trusted only after checks (its key, a checksum of its arrays,
the eigenpairs' residual); a bad one is solved again and replaced, and a folder that
cannot be written leaves the result uncached: both with a :class:`CacheWarning`.

    v_LB = β Σ_{k=1..K} (α_k grad φ_k + β_k J grad φ_k),   α_k, β_k ~ U(−0.5, 0.5),

normalized to unit area-weighted mean norm (the constant φ_0 is skipped: its gradient
vanishes).
"""
import contextlib
import hashlib
import warnings
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from .._checked_archive import read_checked, write_checked
from ..operators import cotan_laplacian
from ..sparse import to_scipy
from .basic import gradient, normalize


def mesh_hash(mesh):
    """A hex digest of the mesh's vertex positions (as float64) and faces: the disk-cache key."""
    digest = hashlib.sha256()
    digest.update(mesh.vertices.detach().to("cpu", torch.float64).contiguous().numpy().tobytes())
    digest.update(mesh.faces.to("cpu").contiguous().numpy().tobytes())
    return digest.hexdigest()[:24]


class CacheWarning(UserWarning):
    """The eigenpair disk cache was repaired or bypassed: a bad file solved again, or a folder not written.

    The eigenpairs returned are right either way; the message names the file or folder and the fault.
    """


def _cache_files(cache_dir, key):
    """Eigenpair files of the mesh with this key, as (number of pairs, path)."""
    found = []
    for path in Path(cache_dir).glob(f"lb-eigenpairs-{key}-*.npz"):
        count = path.stem.rsplit("-", 1)[1]
        if count.isdigit():
            found.append((int(count), path))
    return sorted(found)


def _pencil(mesh):
    """(used, L, mass) on the referenced vertices ``used``: L scipy CSR, mass (|used|,), in the mesh's dtype.

    Unreferenced vertices have no mass and no row: the eigenproblem is posed on the others.
    """
    mass = mesh.vertex_areas.detach().cpu().numpy()
    used = np.flatnonzero(mass > 0)
    return used, to_scipy(cotan_laplacian(mesh))[used][:, used], mass[used]


def _eigenpair_fault(mesh, values, vectors):
    """None if (values (n,), vectors (|V|, n)) solve L φ = λ A_V φ of ``mesh``, else what is wrong.

    Two errors, the largest over the pairs, against √eps of the mesh's dtype (the dtype of the
    solve): the backward error ‖L φ_k − λ_k A_V φ_k‖ / ((‖L‖ + |λ_k| ‖A_V‖) ‖φ_k‖), with ∞-norms
    for the matrices, then |φ_kᵀ A_V φ_k − 1| (the vectors are A_V-normalized). A
    backward-stable solve leaves a few rounding units whatever the mesh's size (≲ 1e-12 in
    float64, ≲ 1e-6 in float32 on the shared meshes); vectors that are not eigenvectors leave
    1e-2 … 1, since L amplifies their rough part.
    """
    if not (np.isfinite(values).all() and np.isfinite(vectors).all()):
        return "holds NaN or inf values"
    tolerance = float(torch.finfo(mesh.dtype).eps) ** 0.5
    used, L, mass = _pencil(mesh)
    L, mass, phi = L.astype(np.float64), mass.astype(np.float64), vectors[used]
    weighted = mass[:, None] * phi
    residual = L @ phi - weighted * values
    matrices = float(abs(L).sum(axis=1).max()) + np.abs(values) * float(mass.max())
    scale = matrices * np.linalg.norm(phi, axis=0)
    # A zero vector gives 0/0: NaN, which fails the comparison below.
    with np.errstate(invalid="ignore", divide="ignore"):
        backward = float((np.linalg.norm(residual, axis=0) / scale).max())
    if not backward <= tolerance:
        return (f"does not hold the eigenpairs of this mesh: the relative residual "
                f"‖L φ − λ A_V φ‖ is {backward:.1e} > {tolerance:.1e} (√eps of {mesh.dtype})")
    normalization = float(np.abs((weighted * phi).sum(axis=0) - 1.0).max())
    if not normalization <= tolerance:
        return (f"does not hold the eigenpairs of this mesh: its vectors are not A_V-normalized "
                f"(|φᵀ A_V φ − 1| = {normalization:.1e} > {tolerance:.1e}, √eps of {mesh.dtype})")
    return None


def _verified(path, mesh, key, count):
    """The (values (count,), vectors (|V|, count)) of a cache file, or a str saying what is wrong with it.

    Checked cheapest first: readable, its key and checksum (:func:`~torchflow._checked_archive.read_checked`),
    shapes and dtype, then the eigenpairs themselves (:func:`_eigenpair_fault`).
    """
    found = read_checked(path, key, ("values", "vectors"), foreign="the eigenpairs of another mesh")
    if isinstance(found, str):
        return found
    values, vectors = found["values"], found["vectors"]
    if (values.dtype, values.shape, vectors.dtype, vectors.shape) != (
            np.float64, (count,), np.float64, (mesh.n_vertices, count)):
        return (f"holds arrays of the wrong shape or dtype (values {values.dtype} {values.shape}, vectors "
                f"{vectors.dtype} {vectors.shape}; this mesh and file name need float64 ({count},) and "
                f"({mesh.n_vertices}, {count}))")
    fault = _eigenpair_fault(mesh, values, vectors)
    return fault if fault is not None else (values, vectors)


def _read_cached(cache_dir, mesh, key, count):
    """(eigenpairs, path, bad): the smallest good file with at least ``count`` pairs and its path, or None, None.

    ``bad`` lists the files found wrong on the way, as (path, what is wrong); they are removed
    where the folder allows it, so that no later read trips on them again.
    """
    bad = []
    for stored, path in _cache_files(cache_dir, key):
        if stored < count:
            continue
        found = _verified(path, mesh, key, stored)
        if not isinstance(found, str):
            return found, path, bad
        bad.append((path, found))
        with contextlib.suppress(OSError):
            path.unlink()
    return None, None, bad


def _write_cached(cache_dir, key, values, vectors):
    """Write the pairs as float64 with their key and checksum, atomically (a temporary file, then a rename)."""
    folder = Path(cache_dir)
    folder.mkdir(parents=True, exist_ok=True)
    values, vectors = np.asarray(values, dtype=np.float64), np.asarray(vectors, dtype=np.float64)
    write_checked(folder / f"lb-eigenpairs-{key}-{len(values)}.npz", key, {"values": values, "vectors": vectors})


def _solve_eigenpairs(mesh, count):
    """(values (count,), vectors (|V|, count)) as numpy arrays (values in the mesh's dtype), ascending."""
    used, L, mass = _pencil(mesh)
    M = scipy.sparse.diags(mass)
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


def _disk_eigenpairs(mesh, count, cache_dir):
    """:func:`_solve_eigenpairs` through the disk cache in ``cache_dir``, warning once per bad file or folder."""
    key = mesh_hash(mesh)
    stored, source, bad = _read_cached(cache_dir, mesh, key, count)
    unwritable = None
    if stored is None:
        stored = _solve_eigenpairs(mesh, count)
        try:
            _write_cached(cache_dir, key, *stored)
        except OSError as error:
            folder = Path(cache_dir)
            unwritable = "it is a file, not a folder" if folder.exists() and not folder.is_dir() else (
                error.strerror or str(error))
    outcome = (f"read {source.name} instead" if source is not None else
               "solved again; not replaced" if unwritable else "solved again and replaced")
    for path, fault in bad:
        warnings.warn(f"eigenpair cache file {path} {fault}; {outcome}", CacheWarning, stacklevel=3)
    if unwritable:
        warnings.warn(f"the eigenpair cache {cache_dir} cannot be written ({unwritable}): "
                      "the eigenpairs are computed without it", CacheWarning, stacklevel=3)
    return stored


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
        A file is used only if it holds this key, matches its checksum and solves the
        eigenproblem to rounding; otherwise it is solved again and replaced. A folder that
        cannot be created or written is not used. Both give a :class:`CacheWarning`.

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
        if cache_dir is None:
            values, vectors = _solve_eigenpairs(mesh, k + 1)
        else:
            values, vectors = _disk_eigenpairs(mesh, k + 1, cache_dir)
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
