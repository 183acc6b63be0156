"""Divergence of face vector fields: div = −gradᵀ G_F ∈ R^{|V|×3|F|}.

(div v)_i = −Σ_{f ∋ i} A_f ⟨∇φ_i, v_f⟩ is the *integrated* (weak) divergence over the
dual cell of vertex i; divide by A_V(i) for a pointwise value. With this sign
div ∘ grad = −L, L the positive semi-definite cotangent Laplacian.
"""
from ..sparse import face_corner_csr
from .gradient import hat_gradients


def div(mesh):
    """Divergence operator, sparse CSR of shape (|V|, 3|F|), face-major columns (3f + c)."""
    weighted = -mesh.face_areas.view(-1, 1, 1) * hat_gradients(mesh.vertices, mesh.faces)
    return face_corner_csr(mesh.faces, weighted, mesh.n_vertices, transpose=True)
