"""Rotation by π/2 in each face's tangent plane: J ∈ R^{3|F|×3|F|}, J v_f = N_f × v_f.

J is block diagonal with the 3×3 cross-product matrices [N_f]×; on tangent fields
J² = −1, and J grad f is (discretely) divergence-free.
"""
import torch

from ..sparse import block_diagonal_csr


def cross_product_matrices(normals):
    """(|F|, 3) → (|F|, 3, 3): [n]× with [n]× w = n × w."""
    zero = torch.zeros_like(normals[:, 0])
    x, y, z = normals.unbind(1)
    return torch.stack(
        [torch.stack([zero, -z, y], 1), torch.stack([z, zero, -x], 1), torch.stack([-y, x, zero], 1)], 1
    )


def rotation(mesh):
    """J, sparse CSR 3|F|×3|F| (face-major rows and columns)."""
    return block_diagonal_csr(cross_product_matrices(mesh.face_normals))
