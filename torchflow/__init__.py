"""torchflow: functional flowlines of tangent vector fields on triangle meshes.

A face field v becomes the sparse derivation D_v = I_FV [v]•ᵀ grad, and the flowlines
from every vertex are X(t) = exp(t D_v) X.
"""
import warnings

# torch flags every CSR construction as beta; the operations used here are stable.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta", category=UserWarning)

from . import fields, meshes, operators  # noqa: E402
from .expm import expm_multiply  # noqa: E402
from .flowlines import FlowlineEscapeWarning, Flowlines, flowlines  # noqa: E402
from .mesh import TriMesh  # noqa: E402
from .tracer import StopReason, Tracer, TraceResult, trace  # noqa: E402
from .operators import CovariantDerivative, covariant_derivative  # noqa: E402
from .validation import MeshError, MeshWarning  # noqa: E402
from . import nn  # noqa: E402  (after the package it builds on)

__version__ = "0.1.0"

__all__ = [
    "CovariantDerivative",
    "FlowlineEscapeWarning",
    "Flowlines",
    "MeshError",
    "MeshWarning",
    "StopReason",
    "TraceResult",
    "Tracer",
    "TriMesh",
    "covariant_derivative",
    "expm_multiply",
    "fields",
    "flowlines",
    "meshes",
    "nn",
    "operators",
    "trace",
]
