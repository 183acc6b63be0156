"""``torch.nn`` layers for flows on meshes: exp(s D_v) · features as a layer, and tangent fields.

* :mod:`torchflow.nn.functional` — :func:`~torchflow.nn.functional.flow`, the layer as a
  function of (mesh, v, features) for any mesh per call.
* :class:`Flow` — the layer, bound to a mesh (``Flow(mesh, t)(v)``) or mesh-free
  (``Flow(t=...)(mesh, v)``).
* Field modules: :class:`FaceField`, :class:`PotentialField`, :class:`SpectralField`
  (one mesh's parameters) and :class:`MLPField` (one network for many meshes).
"""
from . import functional
from .functional import FlowInfo
from .modules import CheckpointWarning, FaceField, Flow, MLPField, PotentialField, SpectralField

__all__ = ["CheckpointWarning", "FaceField", "Flow", "FlowInfo", "MLPField", "PotentialField", "SpectralField", "functional"]
