"""Mass matrices: lumped vertex mass A_V (|V|×|V|) and face mass G_F (3|F|×3|F|).

A_V = diag(A_V(i)), A_V(i) = (1/3) Σ_{f ∋ i} A_F(f) (barycentric lumping).
G_F = diag(A_F repeated 3 times), face-major like :func:`torchflow.operators.grad`.
"""
from ..sparse import diagonal_csr


def mass_matrix(mesh):
    """Lumped (barycentric) vertex mass, sparse CSR diagonal |V|×|V|."""
    return diagonal_csr(mesh.vertex_areas)


def face_mass_matrix(mesh):
    """G_F, sparse CSR diagonal 3|F|×3|F|: entry 3f + c is A_F(f)."""
    return diagonal_csr(mesh.face_areas.repeat_interleave(3))
