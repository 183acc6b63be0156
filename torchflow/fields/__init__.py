"""Tangent face fields, shape (|F|, 3): builders, normalization, random and analytic fields."""
from . import sphere
from .basic import from_function, from_vertex_vectors, gradient, norm, normalize, project, rotate
from .spectral import CacheWarning, laplace_beltrami_eigenpairs, lb_field, random_lb_field

__all__ = [
    "CacheWarning",
    "from_function",
    "from_vertex_vectors",
    "gradient",
    "laplace_beltrami_eigenpairs",
    "lb_field",
    "norm",
    "normalize",
    "project",
    "random_lb_field",
    "rotate",
    "sphere",
]
