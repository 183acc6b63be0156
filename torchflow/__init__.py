"""torchflow: functional flowlines of tangent vector fields on triangle meshes.

A face field v becomes the sparse derivation D_v = I_FV [v]•ᵀ grad, and the flowlines
from every vertex are X(t) = exp(t D_v) X.
"""
from . import fields, meshes, operators
from .expm import expm_multiply
from .flow import FlowlineEscapeWarning, Flowlines, flowlines
from .mesh import TriMesh
from .ordering import SpatialOrder, spatially_ordered
from .tracer import StopReason, Tracer, TraceResult, trace
from .operators import CovariantDerivative, covariant_derivative
from .validation import MeshError, MeshWarning
from . import nn  # after the package it builds on
from . import data

__version__ = "0.1.0"


def __getattr__(name):
    # viz needs matplotlib (and pyvista, when present): imported on first use only.
    if name == "viz":
        import importlib

        return importlib.import_module(".viz", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "CovariantDerivative",
    "FlowlineEscapeWarning",
    "Flowlines",
    "MeshError",
    "MeshWarning",
    "SpatialOrder",
    "StopReason",
    "TraceResult",
    "Tracer",
    "TriMesh",
    "covariant_derivative",
    "data",
    "expm_multiply",
    "fields",
    "flowlines",
    "meshes",
    "nn",
    "operators",
    "spatially_ordered",
    "trace",
    "viz",
]
