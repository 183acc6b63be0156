"""The thesis's analytic test cases on the unit sphere, with their exact flows.

Z is the height function, θ the polar angle from +z, φ the azimuth, β the
normalization factor of the discrete field (so the exact flow uses the same speed):

* v = β ∇Z:   Φ_t(θ, φ) = p(2 arccot(cot(θ/2) e^{βt}), φ)   (points climb to the north pole);
* v = β J∇Z:  Φ_t(θ, φ) = p(θ, φ − βt)                        (J = N × ·, N outward).
"""
from dataclasses import dataclass

import torch

from .basic import gradient, normalize, rotate


@dataclass
class SphereField:
    """A normalized analytic field on a unit-sphere mesh and its exact flow.

    Attributes
    ----------
    field : (|F|, 3) tensor, β times the discrete ∇Z (or J∇Z)
    beta : float, the normalization factor
    kind : "gradient" or "rotation"
    """

    field: torch.Tensor
    beta: float
    kind: str

    def exact_flow(self, points, times):
        """Φ_t(p) for points (P, 3) on the unit sphere and times (n,) → (n, P, 3)."""
        times = torch.as_tensor(times, dtype=points.dtype, device=points.device).view(-1, 1)
        radius = torch.linalg.vector_norm(points, dim=1)
        theta = torch.arccos((points[:, 2] / radius).clamp(-1, 1))
        phi = torch.atan2(points[:, 1], points[:, 0])
        if self.kind == "gradient":
            # 2 arccot(cot(θ/2) e^{βt}) = 2 atan(tan(θ/2) e^{−βt}), stable at the poles.
            theta_t = 2 * torch.atan(torch.tan(theta / 2) * torch.exp(-self.beta * times))
            phi_t = phi.expand_as(theta_t)
        else:
            theta_t = theta.expand(times.shape[0], -1)
            phi_t = phi - self.beta * times
        return radius.unsqueeze(-1) * torch.stack(
            [torch.sin(theta_t) * torch.cos(phi_t), torch.sin(theta_t) * torch.sin(phi_t), torch.cos(theta_t)], dim=-1
        )


def height_gradient(mesh):
    """β ∇Z on a unit-sphere mesh, normalized (eq. 5.3), with its exact flow."""
    field, beta = normalize(mesh, gradient(mesh, mesh.vertices[:, 2]))
    return SphereField(field, 1.0 / float(beta), "gradient")


def height_rotation(mesh):
    """β J∇Z on a unit-sphere mesh, normalized (eq. 5.3), with its exact flow."""
    field, beta = normalize(mesh, rotate(mesh, gradient(mesh, mesh.vertices[:, 2])))
    return SphereField(field, 1.0 / float(beta), "rotation")
