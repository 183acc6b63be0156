"""Laplace–Beltrami eigenfunctions and the thesis's random test fields v_LB.

L φ_k = λ_k A_V φ_k with the cotangent Laplacian L and the lumped mass A_V, solved by
scipy's ``eigsh`` in shift-invert mode (a well-kept sparse eigensolver; this runs once
per mesh on the CPU and the result is cached on the mesh and moved to its device).

    v_LB = β Σ_{k=1..K} (α_k grad φ_k + β_k J grad φ_k),   α_k, β_k ~ U(−0.5, 0.5),

normalized to unit area-weighted mean norm (the constant φ_0 is skipped: its gradient
vanishes).
"""
import weakref

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

from ..operators import cotan_laplacian, grad
from ..operators._sparse import to_scipy
from .basic import normalize

_EIGEN_CACHE = weakref.WeakKeyDictionary()


def laplace_beltrami_eigenpairs(mesh, k):
    """The k+1 smallest eigenpairs of L φ = λ A_V φ (the first is the constant).

    Returns
    -------
    eigenvalues : (k+1,) tensor, ascending, eigenvalues[0] ≈ 0
    eigenvectors : (|V|, k+1) tensor, A_V-orthonormal
    Cached per mesh: a second call with the same or a smaller k costs nothing.
    """
    if k < 1 or k + 1 >= mesh.n_vertices:
        raise ValueError(f"k must be between 1 and |V| - 2 = {mesh.n_vertices - 2}, got {k}")
    cached = _EIGEN_CACHE.get(mesh)
    if cached is None or cached[0].shape[0] < k + 1:
        mass = mesh.vertex_areas.detach().cpu().numpy()
        # Unreferenced vertices have no mass and no row: solve on the others, embed zeros.
        used = np.flatnonzero(mass > 0)
        L = to_scipy(cotan_laplacian(mesh))[used][:, used]
        M = scipy.sparse.diags(mass[used])
        # Shift slightly below 0 so the factorisation of L − σM is non-singular.
        sigma = -1e-8 * float(L.diagonal().max() / mass.max())
        # A fixed start vector makes the result reproducible (ARPACK starts at random).
        start = np.random.default_rng(0).uniform(-1.0, 1.0, size=used.size)
        values, used_vectors = scipy.sparse.linalg.eigsh(L, k=k + 1, M=M, sigma=sigma, which="LM", v0=start)
        # Eigenvectors are defined up to sign: make each one's largest entry positive.
        largest = np.abs(used_vectors).argmax(0)
        used_vectors *= np.sign(used_vectors[largest, np.arange(k + 1)])
        vectors = np.zeros((mesh.n_vertices, k + 1))
        vectors[used] = used_vectors
        order = np.argsort(values)
        cached = (
            torch.from_numpy(values[order]).to(mesh.device, mesh.dtype),
            torch.from_numpy(vectors[:, order]).to(mesh.device, mesh.dtype),
        )
        _EIGEN_CACHE[mesh] = cached
    return cached[0][: k + 1], cached[1][:, : k + 1]


def eigenfunction_gradients(mesh, k):
    """(|F|, 3, k): grad φ_1 … grad φ_k, the gradients of the first k non-constant eigenfunctions."""
    _, vectors = laplace_beltrami_eigenpairs(mesh, k)
    return (grad(mesh) @ vectors[:, 1:]).view(mesh.n_faces, 3, k)


def combine_eigenfunction_gradients(gradients, normals, alpha, beta):
    """Σ_k α_k grad φ_k + β_k N × grad φ_k: (|F|, 3, k), (|F|, 3), (k,), (k,) → (|F|, 3)."""
    return gradients @ alpha + torch.linalg.cross(normals, gradients @ beta, dim=1)


def lb_field(mesh, alpha, beta, *, normalized=True):
    """Σ_k α_k grad φ_k + β_k J grad φ_k over the first K non-constant eigenfunctions.

    Parameters
    ----------
    alpha, beta : (K,) tensors (differentiable)
    normalized : bool
        Divide by the area-weighted mean norm.

    Returns
    -------
    (|F|, 3) tensor.
    """
    if alpha.shape != beta.shape or alpha.ndim != 1:
        raise ValueError(f"alpha and beta must be 1-D of one length, got {tuple(alpha.shape)} and {tuple(beta.shape)}")
    gradients = eigenfunction_gradients(mesh, alpha.shape[0])
    v = combine_eigenfunction_gradients(gradients, mesh.face_normals, alpha.to(mesh.dtype), beta.to(mesh.dtype))
    return normalize(mesh, v)[0] if normalized else v


def random_lb_field(mesh, k=100, seed=0):
    """The thesis's random test field v_LB (normalized), reproducible from ``seed``.

    Returns
    -------
    (|F|, 3) tensor on the mesh's device and dtype.
    """
    generator = np.random.default_rng(seed)
    alpha = torch.from_numpy(generator.uniform(-0.5, 0.5, size=k))
    beta = torch.from_numpy(generator.uniform(-0.5, 0.5, size=k))
    return lb_field(mesh, alpha.to(mesh.device), beta.to(mesh.device))
