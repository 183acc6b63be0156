"""Cotangent Laplacian L ∈ R^{|V|×|V|}, positive semi-definite convention.

L_ij = −(cot α_ij + cot β_ij) / 2 for an edge ij (α, β the angles opposite it),
L_ii = −Σ_{j≠i} L_ij. It equals gradᵀ G_F grad (the Dirichlet energy
∫|∇u|² = uᵀ L u), but is built here from the cotangent formula directly.
"""
import torch

from ..sparse import csr_from_triplets


def corner_cotangents(vertices, faces):
    """(|F|, 3): cotangent of the interior angle at each corner."""
    corners = vertices[faces]
    to_next = corners[:, [1, 2, 0]] - corners
    to_prev = corners[:, [2, 0, 1]] - corners
    dot = (to_next * to_prev).sum(-1)
    cross = torch.linalg.vector_norm(torch.linalg.cross(to_next, to_prev, dim=2), dim=-1)
    return dot / cross


def cotan_laplacian(mesh):
    """Cotangent Laplacian, sparse CSR |V|×|V|, positive semi-definite."""
    cot = corner_cotangents(mesh.vertices, mesh.faces)
    # The angle at corner a is opposite the edge (a+1, a+2).
    i = mesh.faces[:, [1, 2, 0]].reshape(-1)
    j = mesh.faces[:, [2, 0, 1]].reshape(-1)
    half = 0.5 * cot.reshape(-1)
    rows = torch.cat([i, j, i, j])
    cols = torch.cat([j, i, i, j])
    values = torch.cat([-half, -half, half, half])
    return csr_from_triplets(rows, cols, values, (mesh.n_vertices, mesh.n_vertices))
