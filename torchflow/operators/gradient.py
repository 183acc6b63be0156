"""Gradient of piecewise-linear vertex functions: grad ∈ R^{3|F|×|V|}.

On face f = (i, j, k) with unit normal N_f and area A_f the hat function of corner a
has the constant gradient

    ∇φ_a = (N_f × e_a) / (2 A_f),   e_a = x_{a+2} − x_{a+1}  (edge opposite a, CCW),

so (grad u)_f = Σ_a u(f_a) ∇φ_a.  **Row layout: face-major**, row 3f + c holds
coordinate c (x, y, z) of the gradient on face f, so ``(grad @ u).view(|F|, 3)`` is
the per-face gradient and a face field v of shape (|F|, 3) matches ``v.reshape(-1)``.
(libigl and gpytoolbox stack coordinate blocks instead: [all x; all y; all z].)
"""
import torch

from .. import _pages
from .._gather import gather_rows
from ..sparse import face_corner_csr


def rotated_edges(vertices, faces):
    """(|F|, 3, 3): N_f × e_a for each face f and corner a (e_a the edge opposite a).

    Its length is |e_a|; it points into the triangle, towards corner a.
    """
    corners = gather_rows(vertices, faces)
    x0, x1, x2 = corners.unbind(1)
    opposite = torch.stack([x2 - x1, x0 - x2, x1 - x0], dim=1)  # x_{a+2} − x_{a+1}
    cross = torch.linalg.cross(x1 - x0, x2 - x0)
    normals = cross / torch.linalg.vector_norm(cross, dim=1, keepdim=True)
    return torch.linalg.cross(normals.unsqueeze(1).expand_as(opposite), opposite, dim=2)


def hat_gradients(vertices, faces, *, face_cross=None):
    """(|F|, 3, 3): ∇φ_a on face f, indexed [f, a, coordinate].

    Differentiable with respect to ``vertices``. Written as ∇φ_a = w × e_a with
    w = c / |c|² (c = (x1 − x0) × (x2 − x0) = 2 A_f N_f), for corners 1 and 2, and
    ∇φ_0 = −∇φ_1 − ∇φ_2 (the hat functions sum to 1): two (|F|, 3) cross products
    instead of one over all three corners, and the gradients sum to exactly zero.

    Parameters
    ----------
    vertices : (|V|, 3) tensor
    faces : (|F|, 3) long tensor
    face_cross : (|F|, 3) tensor, optional
        c for each face where it is known already (``TriMesh._face_cross``).
    """
    x0, x1, x2 = gather_rows(vertices, faces).unbind(1)
    return hat_gradients_from_edges(x0 - x2, x1 - x0, face_cross)


def hat_gradients_from_edges(e1, e2, face_cross=None):
    """:func:`hat_gradients` from the edges e1 = x0 − x2 and e2 = x1 − x0 of each face, (|F|, 3) each.

    For callers that hold them already (mesh validation gathers the corners once).
    """
    cross = torch.linalg.cross(e2, -e1) if face_cross is None else face_cross
    if torch.is_grad_enabled() and (cross.requires_grad or e1.requires_grad or e2.requires_grad):
        w = cross / torch.linalg.vector_norm(cross, dim=1, keepdim=True).square()
        g1, g2 = torch.linalg.cross(w, e1), torch.linalg.cross(w, e2)
        return torch.stack([-(g1 + g2), g1, g2], dim=1)
    # Outside autograd, the same operations written into one buffer (on huge pages where they
    # pay), w in corner 0's slot until ∇φ_0 replaces it: no temporaries, no stack.
    out = _pages.empty((cross.shape[0], 3, 3), dtype=cross.dtype, device=cross.device)
    w, g1, g2 = out.unbind(1)
    torch.div(cross, torch.linalg.vector_norm(cross, dim=1, keepdim=True).square_(), out=w)
    torch.linalg.cross(w, e1, out=g1)
    torch.linalg.cross(w, e2, out=g2)
    torch.add(g1, g2, out=w).neg_()
    return out


def grad(mesh):
    """Gradient operator, sparse CSR of shape (3|F|, |V|), face-major rows (3f + c)."""
    return face_corner_csr(mesh.faces, hat_gradients(mesh.vertices, mesh.faces), mesh.n_vertices)
