"""Face vector fields: one tangent 3-vector per face, shape (|F|, 3).

Builders (gradient of a vertex function, rotation by J, projection, averaging vertex
vectors, sampling a function at the centroids), the face-wise norm and the thesis's
normalization (eq. 5.3): v / β with β = (1/A_M) Σ_f |v_f| A_F(f), so the area-weighted
mean norm becomes 1.
"""
import math

import torch

from .._gather import dot_rows, gather_rows
from ..field_checks import check_face_field, check_vertex_function
from ..operators import hat_gradients
from .ops import face_gradient, mean_norm, tangential


def gradient(mesh, f):
    """grad f: (|V|,) vertex function → (|F|, 3) tangent field (constant per face).

    (grad f)_f = Σ_a f(f_a) ∇φ_a, the rows of :func:`torchflow.operators.grad` without
    assembling that 3|F| × |V| matrix. Several functions at once: (|V|, k) → (|F|, 3, k).
    """
    check_vertex_function(mesh, f)
    # A mesh whose positions require grad gets fresh gradients, so each call has its own graph.
    gradients = hat_gradients(mesh.vertices, mesh.faces) if mesh.vertices.requires_grad else mesh.hat_gradients
    return face_gradient(gradients, mesh.faces, f)


def rotate(mesh, v):
    """J v = N × v per face: (|F|, 3) → (|F|, 3), a quarter turn in each tangent plane."""
    check_face_field(mesh, v, finite=False)
    return torch.linalg.cross(mesh.face_normals, v, dim=1)


def project(mesh, v):
    """Remove the normal component of each face vector: v − ⟨v, N⟩ N, (|F|, 3)."""
    check_face_field(mesh, v, finite=False)
    return tangential(v, mesh.face_normals)


def from_vertex_vectors(mesh, w):
    """(|V|, 3) vertex vectors → (|F|, 3): the mean of each face's corners, projected."""
    if isinstance(w, torch.Tensor) and w.shape != (mesh.n_vertices, 3):
        raise ValueError(f"w must have shape (|V|, 3) = ({mesh.n_vertices}, 3), got {tuple(w.shape)}")
    check_vertex_function(mesh, w, name="w")
    return project(mesh, gather_rows(w, mesh.faces).mean(1))


def from_function(mesh, function):
    """A field from ``function(centroids) -> vectors``, (|F|, 3) → (|F|, 3), projected."""
    values = function(mesh.face_centroids)
    if not isinstance(values, torch.Tensor):
        values = torch.as_tensor(values, dtype=mesh.dtype, device=mesh.device)
    return project(mesh, values.to(mesh.dtype))


def norm(mesh, v):
    """|v_f| per face, (|F|,)."""
    check_face_field(mesh, v, finite=False)
    return torch.linalg.vector_norm(v, dim=1)


def normalize(mesh, v, *, faces=None, reference=None):
    """Scale v so that its area-weighted mean norm is 1; returns ``(v / β, β)``.

    Parameters
    ----------
    v : (|F|, 3) tensor
    faces : (|F|,) bool tensor, optional
        Normalize on a region only: β is the mean over those faces (the locality
        experiment normalizes v_in and v_out each on its own region).
    reference : float, optional
        The size of what v was computed from, for the rounding check below: for a
        gradient of f, max|f| / mean edge length. Default: v's own mean norm.

    Returns
    -------
    (|F|, 3) tensor, and β as a 0-d tensor (differentiable).

    Raises
    ------
    ValueError
        v has NaN or inf values, or its tangential part is zero or rounding noise (mean
        norm ≤ 1000 ε · max(β, reference)): a field normal to the surface or a gradient
        of a constant would otherwise be blown up to unit size and flowed.
    """
    check_face_field(mesh, v, finite=False)
    weights = mesh.face_areas if faces is None else mesh.face_areas * faces.to(mesh.dtype)
    beta = mean_norm(v, weights)
    _refuse_rounding_noise(mesh, v, weights, float(beta), reference)
    return v / beta, beta


#: A tangential part within this many machine epsilons of the field's size is noise.
ROUNDING_FACTOR = 1000.0


def _refuse_rounding_noise(mesh, v, weights, beta, reference):
    if not math.isfinite(beta):
        raise ValueError("cannot normalize v: it has NaN or inf values")
    if beta == 0:
        raise ValueError("cannot normalize a zero field (its mean norm is 0)")
    size = max(beta, 0.0 if reference is None else float(reference))
    noise = ROUNDING_FACTOR * torch.finfo(v.dtype).eps * size
    v, weights = v.detach(), weights.detach()
    # |v_t| ≥ |v| − |⟨v, N⟩| per face: a mean normal part below β − noise settles it with one
    # dot product per face; the projected field is formed only where it does not.
    normal = float((dot_rows(v, mesh.face_normals).abs_() * weights).sum() / weights.sum())
    if beta - normal > noise:
        return
    tangential = float((norm(mesh, project(mesh, v)) * weights).sum() / weights.sum())
    if not tangential > noise:
        raise ValueError(
            f"cannot normalize v: its tangential part (mean norm {tangential:.3g}) is below rounding "
            f"({noise:.3g}, 1000 eps of its size {size:.3g}): the field is normal to the surface or "
            "numerically zero, and has nothing to flow along"
        )
