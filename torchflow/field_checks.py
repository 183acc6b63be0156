"""Checks of the face fields every public function takes: (|F|, 3), the mesh's dtype and
device, finite, tangent. One convention: a wrong type or dtype is a TypeError, a wrong
shape, device or value a ValueError, and nothing is cast or moved behind the caller's back.
"""
import warnings

import torch

from ._gather import dot_rows

# Relative size of a face's normal component |⟨v_f, N_f⟩| / |v_f| above which a field
# counts as not tangent: far above rounding, far below any intended normal part.
_TANGENT_TOLERANCE = {torch.float64: 1e-8, torch.float32: 1e-4}
# Faces per chunk of the tangency check (see _all_tangent).
_CHUNK = 2**16


class NonTangentFieldWarning(UserWarning):
    """A face field had a component along the face normals, which was discarded."""


def check_face_field(mesh, v, *, name="v", finite=True):
    """Raise a clear error unless ``v`` is an (|F|, 3) tensor of the mesh's dtype and device
    (and, with ``finite``, without NaN or inf)."""
    if not isinstance(v, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape ({mesh.n_faces}, 3), got {type(v).__name__}")
    if v.layout != torch.strided:
        raise TypeError(f"{name} must be a dense tensor, got layout {v.layout} (use .to_dense())")
    if v.shape != (mesh.n_faces, 3):
        raise ValueError(f"{name} must have shape (|F|, 3) = ({mesh.n_faces}, 3), got {tuple(v.shape)}")
    if v.dtype != mesh.dtype:
        raise TypeError(f"{name} has dtype {v.dtype} but the mesh is {mesh.dtype}; convert one of them (mesh.to(dtype=...))")
    if v.device != mesh.device:
        raise ValueError(f"{name} is on {v.device} but the mesh is on {mesh.device}")
    if finite:
        _check_finite(v, name)


def _check_finite(v, name):
    finite_faces = torch.isfinite(v).all(dim=1)
    if not bool(finite_faces.all()):
        bad = torch.nonzero(~finite_faces).flatten()
        raise ValueError(f"{name} has NaN or inf on {bad.numel()} faces, first: {bad[:5].tolist()}")


def tangent_defect(mesh, v):
    """(|F|,): |⟨v_f, N_f⟩| / |v_f| (0 where v_f = 0)."""
    return _defect(v, mesh.face_normals)[0]


def _defect(v, normals):
    norms = torch.linalg.vector_norm(v, dim=1)
    return dot_rows(v, normals).abs_().div_(norms.clamp_min(torch.finfo(v.dtype).tiny)), norms


def _all_tangent(normals, v, tolerance, finite):
    """0-d bool: every face's defect within ``tolerance`` (NaN is not), and with ``finite``
    every |v_f| finite. By chunks of ``_CHUNK`` faces, whose temporaries (a few MB) are reused
    from chunk to chunk, where whole-array ones are fresh memory at millions of faces (a page
    fault per 4 KiB, see :mod:`torchflow._pages`); one host sync, by the caller."""
    verdict = torch.ones((), dtype=torch.bool, device=v.device)
    for start in range(0, v.shape[0], _CHUNK):
        defect, norms = _defect(v[start:start + _CHUNK], normals[start:start + _CHUNK])
        within = defect <= tolerance
        if finite:
            within.logical_and_(torch.isfinite(norms))
        verdict.logical_and_(within.all())
    return verdict


def check_tangent(mesh, v, *, strict=False, name="v", finite=False):
    """Warn (or raise with ``strict=True``) when ``v`` is not tangent to the faces.

    With ``finite``, first raise :func:`check_face_field`'s error on NaN or inf, from the
    same pass over ``v`` (one host sync where all is well). Returns the number of
    non-tangent faces.
    """
    v = v.detach()
    tolerance = _TANGENT_TOLERANCE[v.dtype]
    if bool(_all_tangent(mesh.face_normals, v, tolerance, finite)):
        return 0
    if finite:
        _check_finite(v, name)
    defect, _ = _defect(v, mesh.face_normals)
    off = defect > tolerance
    n_off = int(off.sum())
    if n_off:
        first = torch.nonzero(off).flatten()[:5].tolist()
        message = (
            f"{name} is not tangent on {n_off} of {mesh.n_faces} faces (largest |<v,N>|/|v| = "
            f"{float(defect.max()):.3g} > {tolerance:g}; first faces {first})"
        )
        if strict:
            raise ValueError(message)
        warnings.warn(
            message + "; its normal component does not enter D_v and was discarded "
            "(project with torchflow.fields.project to silence this)",
            NonTangentFieldWarning,
            stacklevel=3,
        )
    return n_off


def check_vertex_function(mesh, f, *, name="f"):
    """Raise a clear error unless ``f`` is a (|V|,) or (|V|, k) tensor of the mesh's dtype and device."""
    if not isinstance(f, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (|V|,) = ({mesh.n_vertices},) or (|V|, k), "
                        f"got {type(f).__name__}")
    if f.ndim not in (1, 2) or f.shape[0] != mesh.n_vertices:
        raise ValueError(f"{name} must have shape (|V|,) = ({mesh.n_vertices},) or (|V|, k), got {tuple(f.shape)}")
    if f.dtype != mesh.dtype:
        raise TypeError(f"{name} has dtype {f.dtype} but the mesh is {mesh.dtype}; convert one of them")
    if f.device != mesh.device:
        raise ValueError(f"{name} is on {f.device} but the mesh is on {mesh.device}")
