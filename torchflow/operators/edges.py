"""The rotated-edge operator E ∈ R^{3|F|×|V|}.

On face f, (E u)_f = Σ_a u(f_a) e_a^⊥ with e_a^⊥ = N_f × e_a the opposite edge rotated
by π/2 in the face plane. Since ∇φ_a = e_a^⊥ / (2 A_f), E = 2 diag(A_F) grad: E needs
no division by the area and stays finite on degenerate faces.
Row layout face-major (3f + c), as :func:`torchflow.operators.grad`.
"""
from ..sparse import face_corner_csr
from .gradient import rotated_edges


def edge_operator(mesh):
    """E, sparse CSR 3|F|×|V|."""
    return face_corner_csr(mesh.faces, rotated_edges(mesh.vertices, mesh.faces), mesh.n_vertices)
