"""Face-wise products with a face vector field v (|F|×3).

[v]• ∈ R^{3|F|×|F|} multiplies a face function s by v (row 3f + c: v_fc s_f);
[v]•ᵀ ∈ R^{|F|×3|F|} takes the face-wise dot product ⟨v_f, w_f⟩ with a face field w.
"""
from ..sparse import block_diagonal_csr


def face_dot(v):
    """[v]•ᵀ, sparse CSR |F|×3|F| (face-major columns)."""
    return block_diagonal_csr(v.reshape(-1, 1, 3))


def face_scale(v):
    """[v]•, sparse CSR 3|F|×|F| (face-major rows)."""
    return block_diagonal_csr(v.reshape(-1, 3, 1))
