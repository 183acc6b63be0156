"""Face-field formulas on plain tensors, batched over leading dimensions, without a mesh.

The mesh-level functions of :mod:`torchflow.fields` and the modules of :mod:`torchflow.nn`
(which hold normals, areas and hat gradients as buffers) both evaluate these.

Shapes: v (…, |F|, 3), normals (|F|, 3), face_areas (|F|,), hat_gradients (|F|, 3, 3),
faces (|F|, 3) long, f (|V|,) or (|V|, k).
"""
import torch

from .._gather import dot_rows, gather_rows


def tangential(v, normals):
    """v − ⟨v, N⟩ N: the part of each face vector in its tangent plane, (…, |F|, 3)."""
    return v - dot_rows(v, normals).unsqueeze(-1) * normals


def mean_norm(v, face_areas):
    """β = Σ_f |v_f| A_F(f) / Σ_f A_F(f), the area-weighted mean norm: (…, |F|, 3) → (…)."""
    return (torch.linalg.vector_norm(v, dim=-1) * face_areas).sum(-1) / face_areas.sum()


def face_gradient(hat_gradients, faces, f):
    """(grad f)_f = Σ_a f(f_a) ∇φ_a: (|V|,) → (|F|, 3), or (|V|, k) → (|F|, 3, k)."""
    return torch.einsum("fac,fa...->fc...", hat_gradients, gather_rows(f, faces))
