"""Area-weighted face → vertex averaging I_FV ∈ R^{|V|×|F|}.

I_FV(i, f) = A_F(f) / (3 A_V(i)) for f ∋ i, else 0: each row sums to 1, so a
constant face function maps to the same constant (rows of unreferenced vertices
are empty).
"""
import torch

from .._gather import gather_rows
from ..sparse import csr_from_triplets


def face_to_vertex_weights(mesh):
    """(|F|, 3): I_FV(f_a, f) for each face f and corner a."""
    areas, corner_areas = mesh.face_areas.view(-1, 1), gather_rows(mesh.vertex_areas, mesh.faces)
    if torch.is_grad_enabled() and (areas.requires_grad or corner_areas.requires_grad):
        return areas / (3.0 * corner_areas)
    # In the gathered buffer: one (|F|, 3) array where the expression makes three (at 2.6M
    # vertices 79 against 147 ms).
    return torch.div(areas, corner_areas.mul_(3.0), out=corner_areas)


def face_to_vertex(mesh):
    """I_FV, sparse CSR |V|×|F|."""
    faces_of_corners = torch.arange(mesh.n_faces, device=mesh.device).repeat_interleave(3)
    return csr_from_triplets(
        mesh.faces.reshape(-1), faces_of_corners, face_to_vertex_weights(mesh).reshape(-1), (mesh.n_vertices, mesh.n_faces)
    )
