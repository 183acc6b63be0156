"""Flowlines from every vertex: X(s) = exp(s D_v) X on a grid of times.

Row p of X(s) is the point reached at time s by the flowline that starts at vertex p
(the flow of the coordinate functions, chapter 4 of the thesis). Seeds other than the
vertices are not part of the method: to start elsewhere, refine the mesh there, or
use :func:`torchflow.trace`.

Flowlines are not constrained to the surface; on coarse or badly shaped meshes they
drift off it, and on meshes with folded or very irregular triangles the flow can blow
up (thesis Fig. 6.12). Two checks make that visible instead of silent:

* always (cheap, on the device): a flowline cannot move further from its start than
  s · max_f |v_f| along the surface, so a sample with a coordinate of X_p(s) − X_p(0)
  above s · max|v| + ``escape_factor`` · ℓ_p (ℓ_p the mean edge length at p) has escaped;
* on request, :meth:`Flowlines.distance_to_surface` (closest points through trimesh,
  on the CPU: about 40 µs a sample) and :meth:`Flowlines.off_surface`, which flags
  samples further than ``factor`` · ℓ_p from the mesh.

Escaped flowlines are reported in ``Flowlines.escaped`` and by a
:class:`FlowlineEscapeWarning`.
"""
import warnings
from dataclasses import dataclass, field as dataclass_field
from pathlib import Path

import numpy as np
import torch

from ._files import atomic_open
from .expm import default_tol, expm_multiply
from .expm.info import ExpmInfo
from .expm.memory import check_solve_memory
from .expm.problem import check_out, refuse_transforms
from . import time_grid
from .mesh import TriMesh
from .operators import CovariantDerivative
from .schemes import SchemeChoice, SchemeWarning, check_scheme, range_certificate, stable_flow


#: Samples × coordinates per block of the escape check: 2 MB of float64, L3-sized (at 163842
#: vertices, 30 samples, two threads: 12.5 ms a check against 14.3 ms for 2**17, 13.3 for 2**19).
_ESCAPE_BLOCK_ELEMENTS = 2**18


class FlowlineEscapeWarning(UserWarning):
    """Some flowlines moved further than the field's speed allows: the flow blew up."""


@dataclass
class Flowlines:
    """The flowlines from every vertex of a mesh.

    Attributes
    ----------
    points : (n, |V|, 3) tensor
        points[i, p] is the flowline from vertex p at time times[i].
    times : (n,) tensor
    mesh : TriMesh
    field : (|F|, 3) tensor, the field as given
    info : solver information from :func:`torchflow.expm_multiply` (matrix products,
        steps, Krylov sizes, error estimate)
    escaped : (|V|,) bool tensor, flowlines that moved further than the speed bound
    escape_factor : float, the margin of that bound in units of the local edge length
    scheme : SchemeChoice, the derivation that ran (``"thesis"`` or ``"stable"``) and why

    ``torch.save(result, path)`` pickles it; ``torch.load``'s default ``weights_only=True``
    reads it back inside ``torch.serialization.safe_globals(torchflow.flow.SAFE_GLOBALS)``
    (``weights_only=False`` also works, for files you trust). ``save`` writes portable files.
    """

    points: torch.Tensor
    times: torch.Tensor
    mesh: object
    field: torch.Tensor
    info: object = None
    escaped: torch.Tensor = None
    escape_factor: float = 1.0
    scheme: SchemeChoice = None
    _distances: torch.Tensor = dataclass_field(default=None, repr=False)

    @property
    def n_samples(self) -> int:
        return self.points.shape[0]

    def polyline(self, vertex):
        """(n, 3): the samples of the flowline from ``vertex``."""
        return self.points[:, vertex]

    def lengths(self):
        """(|V|,): length of each flowline's polyline through its samples."""
        return torch.linalg.vector_norm(self.points[1:] - self.points[:-1], dim=2).sum(0)

    def distance_to_surface(self, *, progress=False):
        """(n, |V|): distance of every sample to the closest point of the mesh.

        Uses trimesh's closest-point query on the CPU (about 40 µs a sample); computed
        once and cached. For flowlines computed with ``project=True`` these are the
        distances of the samples before they were projected (the drift).
        """
        if self._distances is None:
            self._distances = closest_points(self.mesh, self.points, progress=progress)[1]
        return self._distances

    def off_surface(self, factor=1.0):
        """(|V|,) bool: flowlines with a sample further than ``factor`` · ℓ_p from the mesh."""
        threshold = factor * self.mesh.local_edge_lengths
        return (self.distance_to_surface() > threshold).any(0)

    def save(self, path, *, compress=True):
        """Write ``.npz`` (points, times, vertices, faces, field), or ``.ply``/``.obj``/``.vtk`` polylines.

        The format is chosen by the suffix, in any case (``lines.NPZ`` is an archive).
        ``compress`` (``.npz`` only): zip-deflate the arrays; float64 samples shrink to about
        60 % but take some 15 times longer to write.

        The file is written under a temporary name in the same folder and renamed into
        place: a failed write leaves no partial file.
        """
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in (".npz", ".ply", ".obj", ".vtk"):
            raise ValueError(f"unsupported flowline format {suffix!r}: use .npz, .ply, .obj or .vtk")
        if suffix != ".npz" and not compress:
            raise ValueError(f"compress=False applies to .npz files only, not {suffix!r}")
        if suffix == ".npz":
            # Through an open file: numpy appends ".npz" to a name that lacks it in lower case.
            with atomic_open(path, "wb") as handle:
                (np.savez_compressed if compress else np.savez)(
                    handle,
                    points=self.points.detach().cpu().numpy(),
                    times=self.times.detach().cpu().numpy(),
                    vertices=self.mesh.vertices.detach().cpu().numpy(),
                    faces=self.mesh.faces.cpu().numpy(),
                    field=self.field.detach().cpu().numpy(),
                )
        else:
            from .viz.export import save_polylines

            save_polylines(path, self.points)
        return path


#: The classes a pickled :class:`Flowlines` holds, for ``torch.serialization.safe_globals``.
SAFE_GLOBALS = [Flowlines, TriMesh, ExpmInfo, SchemeChoice]


def closest_points(mesh, points, *, progress=False, chunk=20000):
    """Closest points on the mesh to ``points`` (..., 3) and their distances (...).

    trimesh's proximity query, on the CPU, in chunks (with a tqdm bar when asked).
    """
    from trimesh.proximity import closest_point

    surface = mesh.to_trimesh()
    flat = points.detach().reshape(-1, 3).cpu().numpy()
    starts = range(0, flat.shape[0], chunk)
    if progress:
        from tqdm import tqdm

        starts = tqdm(starts, desc="closest points", unit="chunk")
    found = [closest_point(surface, flat[i : i + chunk]) for i in starts]
    closest = torch.from_numpy(np.concatenate([f[0] for f in found])).to(points).view(points.shape)
    distances = torch.from_numpy(np.concatenate([f[1] for f in found])).to(points).view(points.shape[:-1])
    return closest, distances


def flowlines(
    mesh,
    v,
    t=None,
    n=None,
    *,
    times=None,
    method="krylov",
    tol=None,
    scheme="auto",
    strict=False,
    project=False,
    escape_factor=1.0,
    operator=None,
    out=None,
    sample_dtype=None,
    **options,
):
    """Flowlines of the face field ``v`` from every vertex, X(s) = exp(s D_v) X.

    Parameters
    ----------
    mesh : TriMesh
    v : (|F|, 3) tensor, tangent, of the mesh's dtype and device
        Used exactly as given (no hidden rescaling); normalize with
        :func:`torchflow.fields.normalize` for the thesis's parameters.
    t : float
        Flow time; samples at ``linspace(0, t, n)``. In units of the characteristic
        length: ``t = 0.1 * mesh.characteristic_length``. Negative t flows backwards.
    n : int, optional
        Number of samples, default round(300 · |t| / r_M), at least 2.
    times : 1-D sequence, optional
        Explicit sample times instead of t and n (monotone, any start).
    method, tol, **options
        Passed to :func:`torchflow.expm_multiply` ("krylov", "taylor", "ode", "dense").
    scheme : {"auto", "thesis", "stable"}
        The derivation (:mod:`torchflow.schemes`): ``"thesis"`` D_v = I_FV [v]•ᵀ grad;
        ``"stable"`` the monotone S_v, whose samples stay near the mesh's convex hull on any
        mesh (within 1/4 · |t| · max|v|), first order and diffusive but corrected for its
        normal drift; ``"auto"`` (default) the thesis's flow where every sample stays within
        the mesh's bounding box widened by 10 % and within the speed bound, the stable one
        otherwise, with a :class:`~torchflow.schemes.SchemeWarning`. ``Flowlines.scheme``
        says which ran and why.
    strict : bool
        Raise instead of warning when v is not tangent.
    project : bool
        Snap every sample to its closest point on the mesh. The functional flowlines
        drift off coarse meshes by O(edge length); projecting puts them back on the
        surface (for pictures and for comparisons with surface tracers) but is a
        closest-point query per sample on the CPU (about 40 µs a sample, so ~2 s for
        50k samples) and breaks differentiability in the positions. The escape test
        runs on the unprojected samples.
    escape_factor : float
        Margin, in local edge lengths, of the escape test (see the module notes).
    operator : CovariantDerivative, optional
        The thesis's D_v builder (schemes "thesis" and "auto"); default the one cached on
        the mesh (:meth:`CovariantDerivative.of`), so the pattern is computed once per mesh.
    out : (n, |V|, 3) tensor, optional
        Where to write the samples (reused across calls, e.g. at millions of vertices,
        where the samples are the largest array: 1.9 GB for 30 samples of 2.6M vertices
        in float64). Of the mesh's dtype or float32, contiguous, on the mesh's device. The
        stable scheme's flowlines are solved in a buffer of their own and copied into it.
    sample_dtype : torch.dtype, optional
        float32 samples of a float64 solve (half the memory; each sample rounded once).
        Default: the mesh's dtype, or ``out``'s.

    Returns
    -------
    Flowlines
        ``.points`` has shape (n, |V|, 3).

    Raises
    ------
    TypeError
        mesh not a TriMesh; a field, times or out of the wrong type or dtype.
    ValueError
        t not finite, n below 2, t together with times; wrong shapes or devices.
    SolveMemoryError
        (a MemoryError) the samples and the solver's basis would not fit in the memory
        available; raised before anything is allocated.
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"mesh must be a torchflow.TriMesh, got {type(mesh).__name__}")
    refuse_transforms(v, mesh.vertices, t, times)

    def check_memory(count):
        check_solve_memory(mesh.n_vertices, 3, 0 if out is not None else count, mesh.dtype, mesh.device,
                           method=method, options=options, output_dtype=sample_dtype)

    sample_times = time_grid.sample_times(mesh, t, n, times, check_memory=check_memory)
    if sample_dtype is not None and out is None:
        if sample_dtype not in (torch.float32, torch.float64):
            raise TypeError(f"sample_dtype must be torch.float32 or torch.float64, got {sample_dtype}")
        out = torch.empty((len(sample_times), mesh.n_vertices, 3), dtype=sample_dtype, device=mesh.device)
    elif sample_dtype is not None and out.dtype != sample_dtype:
        raise TypeError(f"out has dtype {out.dtype} but sample_dtype is {sample_dtype}; give one of them")
    check_scheme(scheme)
    check_out(out, mesh.vertices, len(sample_times), False, inputs=[("the mesh's vertices", mesh.vertices)])
    if operator is not None and scheme == "stable":
        raise ValueError("operator builds the thesis's D_v, which scheme='stable' does not use: leave it out")
    solve_options = dict(method=method, tol=tol, out=out, **options)
    choice = SchemeChoice("stable", "asked for")
    if scheme != "stable":
        build = CovariantDerivative.of(mesh) if operator is None else operator
        D = build(v, strict=strict)
        points, info = expm_multiply(D, mesh.vertices, sample_times, return_info=True, **solve_options)
        escaped = escape_mask(mesh, v, points, sample_times, factor=escape_factor)
        choice = SchemeChoice("thesis", "asked for")
        if scheme == "auto":
            failed = escaped | range_certificate(
                mesh.vertices, points, default_tol(mesh.dtype, tol), extent=mesh.bbox_diagonal
            )
            count = int(failed.sum())
            if count:
                first = torch.nonzero(failed).flatten()[:5].tolist()
                choice = SchemeChoice("stable", f"{count} of {mesh.n_vertices} thesis flowlines left the bounding box "
                                      f"widened by 10 % or the speed bound (first vertices {first})", failed)
                warnings.warn(f"scheme='auto' ran the stable derivation: {choice.reason}. See Flowlines.scheme.",
                              SchemeWarning, stacklevel=2)
            else:
                choice = SchemeChoice("thesis", "every thesis flowline stayed within the bounding box widened by 10 % "
                                      "and the speed bound", failed)
    if choice.scheme == "stable":
        points, info = stable_flow(mesh, v, mesh.vertices, sample_times, flowlines=True, strict=strict,
                                   check=scheme == "stable", **solve_options)
        escaped = escape_mask(mesh, v, points, sample_times, factor=escape_factor)
    warn_escaped(escaped, escape_factor)
    distances = None
    if project:
        points, distances = closest_points(mesh, points, progress=points.shape[0] * points.shape[1] > 10**6)
    return Flowlines(points, sample_times, mesh, v, info, escaped, escape_factor, scheme=choice, _distances=distances)


def escaped_flowlines(mesh, v, points, times, *, factor=1.0):
    """(|V|,) bool: flowlines with a sample beyond the speed bound (see :func:`escape_mask`), with a warning."""
    escaped = escape_mask(mesh, v, points, times, factor=factor)
    warn_escaped(escaped, factor, stacklevel=3)
    return escaped


def escape_mask(mesh, v, points, times, *, factor=1.0):
    """(|V|,) bool: flowlines with a sample beyond the speed bound.

    Sample i of flowline p has escaped when it is not finite or when a coordinate of its
    displacement exceeds the bound, max_c |points[i, p, c] − X_p,c| > |times[i]| · max_f |v_f|
    + factor · ℓ_p, ℓ_p the mean length of the edges at p: no path on the surface at speed
    ≤ max|v| gets that far. (The largest coordinate is at most the Euclidean distance, so a
    flagged flowline has certainly escaped; escapes grow exponentially, so the √3 between the
    two norms loses none in practice, and the test is elementwise: the samples are read once.)

    Parameters
    ----------
    v : (|F|, 3) tensor; points : (n, |V|, 3) tensor; times : (n,) tensor
    """
    speed = torch.linalg.vector_norm(v.detach(), dim=1).max()
    start = mesh.vertices.detach()
    allowance = (times.detach().abs() * speed).view(-1, 1, 1)
    points = points.detach()
    farthest = torch.empty_like(start)
    # Blocks of vertices across all samples: each block's displacements stay in cache, so the
    # samples are read from memory once (a pass per sample streams them through four times).
    block = max(1, _ESCAPE_BLOCK_ELEMENTS // (3 * max(1, points.shape[0])))
    for begin in range(0, start.shape[0], block):
        rows = slice(begin, begin + block)
        displacement = (points[:, rows] - start[rows]).abs_().sub_(allowance)
        # amax propagates NaN, so non-finite samples count as escaped. (Over the samples only:
        # a reduction over them and the size-3 coordinate axis together is several times slower.)
        torch.amax(displacement, dim=0, out=farthest[rows])
    # Written as not-within so that NaN samples count as escaped too.
    return ~(farthest.amax(1) <= factor * mesh.local_edge_lengths)


def warn_escaped(escaped, factor, *, stacklevel=3):
    """A :class:`FlowlineEscapeWarning` naming the escaped flowlines, if any."""
    count = int(escaped.sum())
    if count:
        first = torch.nonzero(escaped).flatten()[:5].tolist()
        warnings.warn(
            f"{count} of {escaped.shape[0]} flowlines moved further than the field's speed allows "
            f"(by more than {factor:g} local edge lengths; first vertices {first}): the flow blew up, "
            "typically on folded or very irregular triangles. See Flowlines.escaped.",
            FlowlineEscapeWarning,
            stacklevel=stacklevel,
        )
