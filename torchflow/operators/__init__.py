"""Discrete operators on triangle meshes, as torch sparse CSR tensors (one file per concept).

Sizes: grad 3|F|×|V| (face-major rows 3f + c), div |V|×3|F|, cotan_laplacian |V|×|V|,
mass_matrix |V|×|V|, face_mass_matrix (G_F) 3|F|×3|F|, face_to_vertex (I_FV) |V|×|F|,
face_dot ([v]•ᵀ) |F|×3|F|, face_scale ([v]•) 3|F|×|F|, rotation (J) 3|F|×3|F|,
edge_operator (E) 3|F|×|V|, covariant_derivative (D_v) |V|×|V|, StableDerivative (S_v) |V|×|V|.
"""
from ..sparse import csr_tensor
from ..field_checks import NonTangentFieldWarning, check_tangent, tangent_defect
from .derivation import CovariantDerivative, covariant_derivative
from .stable_derivation import StableDerivative
from .averaging import face_to_vertex
from .cross_products import cross_product_matrices, rotation
from .divergence import div
from .edges import edge_operator
from .face_products import face_dot, face_scale
from .gradient import grad, hat_gradients
from .laplacian import corner_cotangents, cotan_laplacian
from .mass import face_mass_matrix, mass_matrix

__all__ = [
    "CovariantDerivative",
    "NonTangentFieldWarning",
    "StableDerivative",
    "check_tangent",
    "corner_cotangents",
    "cotan_laplacian",
    "covariant_derivative",
    "csr_tensor",
    "cross_product_matrices",
    "div",
    "edge_operator",
    "face_dot",
    "face_mass_matrix",
    "face_scale",
    "face_to_vertex",
    "grad",
    "hat_gradients",
    "mass_matrix",
    "rotation",
    "tangent_defect",
]
