"""Images of a mesh, an optional face function and flowlines, headless.

:func:`render` draws with VTK (through pyvista, off-screen) when it can render here,
and otherwise with a pure-matplotlib (Agg) fallback that projects, shades and
depth-sorts the triangles itself. Both backends share the cameras of
:mod:`torchflow.viz.cameras` and the colours computed here, so they draw the same
picture; the returned image says which one drew it (``image.backend``), and the
choice is logged on the ``torchflow.viz`` logger.
"""
from __future__ import annotations

import functools
import logging
import os
import re
import subprocess
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._files import atomic_path
from .arrays import as_points, to_index_array, to_numpy
from .cameras import Camera, default_views, fit_camera
from .colors import color_limits, colormap, face_colors, lightened, line_colors

logger = logging.getLogger("torchflow.viz")

#: Lines drawn at most when ``max_lines=None``. More lines than this hide the face
#: colours at 1200x900 anyway, and the matplotlib backend stays near a second.
DEFAULT_MAX_LINES = 4000

MESH_COLOR = (0.78, 0.78, 0.80)
BACKEND_NAMES = ("auto", "pyvista", "matplotlib")

# Lines lie on the faces they cross; without a lift they z-fight with the surface
# (VTK) or tie with it in the depth sort (matplotlib).
_LIFT_FRACTION = 2e-3
_COLORBAR_FRACTION = 0.12
_COLORBAR_MIN_WIDTH = 80
_TITLE_FRACTION = 0.07
# Under the default black lines, face colours are blended this far towards white
# (colour bar included): black on viridis' dark end would vanish.
_LIGHTEN = 0.3


class RenderedImage(np.ndarray):
    """An (H, W, 3) uint8 RGB image that remembers which backend drew it.

    Attributes
    ----------
    backend : str
        ``"pyvista"`` or ``"matplotlib"``.
    """

    def __new__(cls, array, backend):
        image = np.asarray(array).view(cls)
        image.backend = backend
        return image

    def __array_finalize__(self, obj):
        self.backend = getattr(obj, "backend", None)


@dataclass
class Scene:
    """Everything a backend draws, as float64 numpy arrays (colours in [0, 1])."""

    vertices: np.ndarray  # (|V|, 3)
    faces: np.ndarray  # (|F|, 3) int64
    face_normals: np.ndarray  # (|F|, 3) unit
    face_centroids: np.ndarray  # (|F|, 3)
    face_rgb: np.ndarray  # (|F|, 3)
    closed: bool
    lines: np.ndarray | None  # (n, L, 3), lifted off the surface
    line_normals: np.ndarray | None  # (n, L, 3), normal of the nearest vertex
    line_rgba: np.ndarray | None  # (n, 4), colour of sample i of every line
    line_width: float
    face_values: np.ndarray | None  # (|F|,)
    cmap: object
    clim: tuple | None
    colorbar_title: str | None
    title: str | None


def vertex_normals(vertices, faces):
    """Area-weighted unit vertex normals.

    Parameters
    ----------
    vertices : (|V|, 3) ndarray
    faces : (|F|, 3) integer ndarray

    Returns
    -------
    (|V|, 3) ndarray
        Zero for vertices that no face uses.
    """
    corners = vertices[faces]
    weighted = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], weighted)
    norms = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, norms, out=np.zeros_like(normals), where=norms > 0)


def _subsample_lines(points, max_lines):
    count = points.shape[1]
    if count <= max_lines:
        return points
    # A fixed seed keeps images reproducible; a random subset of vertices spreads
    # evenly over the surface where an index stride could follow vertex order.
    keep = np.sort(np.random.default_rng(0).choice(count, size=max_lines, replace=False))
    return points[:, keep]


def _prepare_lines(points, vertices, normals, lift):
    from scipy.spatial import cKDTree

    finite = np.isfinite(points).all(axis=(0, 2))
    if not finite.all():
        logger.info("dropping %d flowlines with non-finite samples", int((~finite).sum()))
        points = points[:, finite]
    if points.shape[1] == 0:
        return None, None
    _, nearest = cKDTree(vertices).query(points.reshape(-1, 3))
    line_normals = normals[nearest].reshape(points.shape)
    return points + lift * line_normals, line_normals


def _build_scene(mesh, flowlines, face_values, *, max_lines, cmap, clim, line_cmap, line_width,
                 colorbar_title, title):
    vertices = to_numpy(mesh.vertices, "mesh.vertices")
    faces = to_index_array(mesh.faces)
    corners = vertices[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    lengths = np.linalg.norm(cross, axis=1, keepdims=True)
    face_normals = np.divide(cross, lengths, out=np.zeros_like(cross), where=lengths > 0)
    scene = Scene(
        vertices=vertices, faces=faces, face_normals=face_normals, face_centroids=corners.mean(axis=1),
        face_rgb=np.tile(MESH_COLOR, (len(faces), 1)), closed=bool(getattr(mesh, "is_closed", False)),
        lines=None, line_normals=None, line_rgba=None,
        line_width=float(line_width), face_values=face_values, cmap=colormap(cmap), clim=None,
        colorbar_title=colorbar_title, title=title,
    )
    if face_values is not None:
        scene.clim = color_limits(face_values, clim)
        if flowlines is not None and line_cmap is None:
            scene.cmap = lightened(scene.cmap, _LIGHTEN)
        scene.face_rgb = face_colors(face_values, scene.cmap, scene.clim)
    if flowlines is not None:
        points, times = flowlines
        diagonal = float(np.linalg.norm(np.ptp(vertices, axis=0)))
        scene.lines, scene.line_normals = _prepare_lines(
            _subsample_lines(points, max_lines), vertices, vertex_normals(vertices, faces), _LIFT_FRACTION * diagonal
        )
        if times is None or times[-1] == times[0]:
            times = np.arange(points.shape[0], dtype=np.float64)
        scene.line_rgba = line_colors((times - times[0]) / (times[-1] - times[0]), line_cmap, face_values is not None)
    return scene


_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_PROBE = """
import pyvista as pv
plotter = pv.Plotter(off_screen=True, window_size=(64, 48))
plotter.add_mesh(pv.Sphere(), color="red", lighting=False)
image = plotter.screenshot(return_img=True)
plotter.close()
raise SystemExit(0 if ((image[..., 0] > 200) & (image[..., 1] < 60)).mean() > 0.05 else 3)
"""


@functools.lru_cache(maxsize=None)
def _probe_pyvista():
    try:
        import pyvista  # noqa: F401
    except ImportError as error:
        return False, f"pyvista is not installed ({error}); pip install pyvista"
    # A VTK without a usable OpenGL context can abort the interpreter instead of
    # raising, so the first render is tried in a child process. Without an X
    # display, VTK's wheels would try X first and log an error before falling back;
    # choosing EGL (then OSMesa) up front keeps the log clean.
    candidates = [None]
    if not os.environ.get("DISPLAY") and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ:
        candidates = ["vtkEGLRenderWindow", "vtkOSOpenGLRenderWindow", None]
    failures = []
    for window in candidates:
        env = dict(os.environ)
        if window:
            env["VTK_DEFAULT_OPENGL_WINDOW"] = window
        try:
            result = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, timeout=60)
        except subprocess.TimeoutExpired:
            failures.append(f"{window or 'default window'}: timed out")
            continue
        if result.returncode == 0:
            if window:
                os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = window
            return True, f"VTK renders off-screen with {window or 'its default window'}"
        tail = _ANSI.sub("", result.stderr.decode(errors="replace")).strip().splitlines()[-1:] or [""]
        failures.append(f"{window or 'default window'}: exit {result.returncode} {tail[0]}")
    return False, "VTK cannot render off-screen here (" + "; ".join(failures) + ")"


def pyvista_available():
    """Whether the pyvista backend can render here, and why not.

    The first call renders a tiny scene in a child process (about a second) and
    may set ``VTK_DEFAULT_OPENGL_WINDOW`` for this process; the answer is cached.

    Returns
    -------
    ok : bool
    reason : str
    """
    return _probe_pyvista()


def _camera_specs(camera, views):
    def is_direction(spec):
        if isinstance(spec, (str, Camera)):
            return False
        try:
            return np.asarray(spec, dtype=np.float64).shape == (3,)
        except (TypeError, ValueError):
            return False

    if camera is None:
        return default_views(views)
    if isinstance(camera, (str, Camera)) or is_direction(camera):
        if views != 1:
            raise ValueError(f"views={views} needs a list of {views} cameras, or camera=None for the default views")
        return [camera]
    specs = list(camera)
    if not specs or views not in (1, len(specs)):
        raise ValueError(f"views={views} but {len(specs)} cameras were given")
    return specs


def render(mesh, flowlines=None, face_values=None, *, path=None, camera=None, size=(1200, 900), views=1,
           line_width=1.5, cmap="viridis", clim=None, title=None, backend="auto", max_lines=None,
           line_cmap=None, colorbar_title=None, up_axis="z"):
    """Draw a shaded mesh, an optional face function and flowlines coloured by time.

    Parameters
    ----------
    mesh : TriMesh
        Anything with ``.vertices`` (|V|, 3) and ``.faces`` (|F|, 3).
    flowlines : Flowlines-like or (n, S, 3) tensor or array, optional
        ``points[i, s]`` is sample i of line s (S = |V| for flowlines from every
        vertex, but any S works). Drawn as polylines that change along time,
        dark to bright over the plain mesh and faint to opaque black over face
        colours (see :func:`line_colors`), so the direction of the flow reads at a
        glance. Lines with non-finite samples are left out.
    face_values : (|F|,) tensor or array, optional
        A function on the faces (e.g. the field norm |v_f|), drawn as face colour
        with a colour bar; NaN faces are grey. Under flowlines in their default
        colours the colour map is lightened by 30% (the colour bar too), so the
        black lines stay visible on its dark end.
    path : str or Path, optional
        Also write the image there as PNG (parent folders are created; written under a
        temporary name and renamed, so a failed write leaves no partial file).
    camera : str, (3,) array_like, Camera or sequence of them, optional
        A named view (see :data:`torchflow.viz.cameras.VIEWS`), a direction from
        the object towards the eye, or a ready :class:`Camera`; a sequence gives
        one view each. Named views and directions are fitted to the mesh and lines.
        Default: :func:`~torchflow.viz.cameras.default_views` of ``views``.
    size : (int, int), default (1200, 900)
        Width and height in pixels of one view; the image is ``views * width``
        wide. The colour bar (at the right) and the title (at the top) take
        strips of it rather than covering the object.
    views : int, default 1
        Number of views side by side (only with ``camera=None`` or a sequence of
        that length).
    line_width : float, default 1.5
        Line width in pixels.
    cmap : str or matplotlib Colormap, default "viridis"
        Colour map of ``face_values``.
    clim : (float, float), optional
        Range of ``face_values`` mapped to the colour map; default their min and max.
    title : str, optional
        Text at the top of the image.
    backend : {"auto", "pyvista", "matplotlib"}, default "auto"
        "auto" uses pyvista when :func:`pyvista_available` and falls back to
        matplotlib (with a warning) if pyvista fails; "pyvista" raises instead.
    max_lines : int, optional
        Draw at most this many lines, a fixed random subset (the same for both
        backends). Default :data:`DEFAULT_MAX_LINES` = 4000.
    line_cmap : str or matplotlib Colormap, optional
        Colour ramp along the lines (start to end); default see :func:`line_colors`.
    colorbar_title : str, optional
        Label of the colour bar.
    up_axis : {"z", "y"}, default "z"
        Up axis of the mesh, for the named views.

    Returns
    -------
    RenderedImage
        (H, W, 3) uint8 RGB array, H = ``size[1]``, W = ``views * size[0]``, with
        ``.backend`` naming the backend that drew it.
    """
    if backend not in BACKEND_NAMES:
        raise ValueError(f"backend must be one of {BACKEND_NAMES}, got {backend!r}")
    width, height = (int(s) for s in size)
    if width < 16 or height < 16:
        raise ValueError(f"size must be at least (16, 16) pixels, got {size}")
    if face_values is not None:
        face_values = to_numpy(face_values, "face_values")
        if face_values.shape != (mesh.n_faces,):
            raise ValueError(
                f"face_values must have shape ({mesh.n_faces},), one value per face, got {face_values.shape}"
            )
    lines = as_points(flowlines) if flowlines is not None else None
    if max_lines is not None and (not isinstance(max_lines, (int, np.integer)) or max_lines < 1):
        raise ValueError(f"max_lines must be a positive integer, got {max_lines!r}")

    chosen = backend
    if backend != "matplotlib":
        ok, reason = pyvista_available()
        if not ok and backend == "pyvista":
            raise RuntimeError(f"backend='pyvista' cannot render: {reason}")
        chosen = "pyvista" if ok else "matplotlib"
        if not ok:
            logger.info("pyvista backend unavailable, using matplotlib: %s", reason)

    specs = _camera_specs(camera, views)
    image_width = len(specs) * width
    bar_width = 0
    if face_values is not None:
        bar_width = min(image_width // 3, max(_COLORBAR_MIN_WIDTH, round(_COLORBAR_FRACTION * width)))
    title_height = min(height // 4, round(_TITLE_FRACTION * height)) if title else 0
    view_size = (image_width - bar_width, height - title_height)

    scene = _build_scene(
        mesh, lines, face_values, max_lines=max_lines or DEFAULT_MAX_LINES, cmap=cmap, clim=clim,
        line_cmap=line_cmap, line_width=line_width, colorbar_title=colorbar_title, title=title,
    )
    fit_points = scene.vertices if scene.lines is None else np.concatenate([scene.vertices, scene.lines.reshape(-1, 3)])
    aspect = view_size[0] / len(specs) / view_size[1]
    cameras = [spec if isinstance(spec, Camera) else fit_camera(fit_points, spec, aspect=aspect, up_axis=up_axis)
               for spec in specs]

    if chosen == "pyvista":
        from . import _vtk

        try:
            image = _vtk.draw_scene(scene, cameras, *view_size)
        except Exception as error:
            if backend != "auto":
                raise
            warnings.warn(f"pyvista rendering failed ({error!r}); falling back to matplotlib", RuntimeWarning,
                          stacklevel=2)
            chosen = "matplotlib"
    if chosen == "matplotlib":
        from . import _mpl

        image = _mpl.draw_scene(scene, cameras, *view_size)
    image = _annotate(image, scene, bar_width, title_height)
    logger.info("rendered %dx%d image with the %s backend", image.shape[1], image.shape[0], chosen)
    image = RenderedImage(np.ascontiguousarray(image, dtype=np.uint8), chosen)
    if path is not None:
        _write_png(path, image)
    return image


def _annotate(image, scene, bar_width, title_height):
    # Colour bar and title come from matplotlib for both backends: they look the
    # same, and VTK's text renderer mangles "|" (as in "|v|"). Each gets its own
    # strip so neither covers the object.
    from ._mpl import colorbar_strip, title_strip

    if bar_width:
        image = np.concatenate([image, colorbar_strip(scene, bar_width, image.shape[0])], axis=1)
    if title_height:
        image = np.concatenate([title_strip(scene.title, image.shape[1], title_height), image], axis=0)
    return image


def _write_png(path, image):
    from matplotlib.image import imsave

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        imsave(temporary, np.asarray(image), format="png")
