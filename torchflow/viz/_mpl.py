"""Matplotlib (Agg) backend: own projection, flat shading and painter's algorithm.

mplot3d sorts whole collections by depth, so lines drawn with a mesh would end up
all in front of it or all behind it. Here the triangles are projected with the
shared :class:`~torchflow.viz.cameras.Camera`, sorted back to front, and cut into
depth slabs; each slab's line segments are drawn right after its triangles, so
nearer surface covers farther lines. On closed meshes back faces and line segments
on the far side are dropped first, which halves the work and removes the leaks the
slabs would let through.
"""
from __future__ import annotations

import math

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.ticker import FormatStrFormatter

_DPI = 100
_SLABS = 32
_AMBIENT, _DIFFUSE = 0.35, 0.65
# Drawing each triangle's edge in its own colour closes the hairline cracks that
# antialiasing leaves between neighbours.
_EDGE_WIDTH_PT = 0.3


def _project(points, eye, right, up, forward, tan_half):
    relative = points - eye
    depth = relative @ forward
    with np.errstate(divide="ignore", invalid="ignore"):
        screen = np.stack([relative @ right, relative @ up], axis=-1) / (depth * tan_half)[..., None]
    return screen, depth


def _draw_view(ax, scene, camera):
    right, up, forward = camera.basis()
    eye = np.asarray(camera.position, dtype=np.float64)
    tan_half = math.tan(math.radians(camera.view_angle) / 2)
    screen, vertex_depth = _project(scene.vertices, eye, right, up, forward, tan_half)

    to_eye = eye - scene.face_centroids
    cosine = np.einsum("ij,ij->i", scene.face_normals, to_eye) / np.linalg.norm(to_eye, axis=1)
    keep = (vertex_depth[scene.faces] > 0).all(axis=1)
    if scene.closed:
        keep &= cosine > 0
    face_depth = (scene.face_centroids[keep] - eye) @ forward
    order = np.argsort(-face_depth, kind="stable")
    faces = np.flatnonzero(keep)[order]
    face_depth = face_depth[order]
    # Headlight shading; |cos| lights both sides of open surfaces.
    colors = scene.face_rgb[faces] * (_AMBIENT + _DIFFUSE * np.abs(cosine[faces]))[:, None]
    polygons = screen[scene.faces[faces]]

    segments = segment_colors = segment_depth = None
    if scene.lines is not None:
        line_screen, line_depth = _project(scene.lines, eye, right, up, forward, tan_half)
        visible = line_depth > 0
        if scene.closed:
            visible &= np.einsum("isk,isk->is", scene.line_normals, eye - scene.lines) > 0
        ok = visible[:-1] & visible[1:]
        segments = np.stack([line_screen[:-1], line_screen[1:]], axis=2)[ok]
        segment_depth = (0.5 * (line_depth[:-1] + line_depth[1:]))[ok]
        rgba = 0.5 * (scene.line_rgba[:-1] + scene.line_rgba[1:])
        segment_colors = np.broadcast_to(rgba[:, None], ok.shape + (4,))[ok]

    if len(faces) == 0:
        edges = np.array([-np.inf, np.inf])
    else:
        edges = np.quantile(face_depth, np.linspace(0, 1, _SLABS + 1))
        edges[0], edges[-1] = -np.inf, np.inf
    face_slab = np.searchsorted(edges, face_depth, side="right") - 1
    segment_slab = None if segments is None else np.searchsorted(edges, segment_depth, side="right") - 1
    line_width_pt = scene.line_width * 72 / _DPI
    for rank, slab in enumerate(range(len(edges) - 2, -1, -1)):
        chosen = face_slab == slab
        if chosen.any():
            ax.add_collection(PolyCollection(
                polygons[chosen], facecolors=colors[chosen], edgecolors=colors[chosen],
                linewidths=_EDGE_WIDTH_PT, zorder=2 * rank,
            ))
        if segments is not None:
            chosen = segment_slab == slab
            if chosen.any():
                ax.add_collection(LineCollection(
                    segments[chosen], colors=segment_colors[chosen], linewidths=line_width_pt,
                    capstyle="round", zorder=2 * rank + 1,
                ))


def draw_scene(scene, cameras, width, height):
    """Render ``scene`` from each camera, side by side.

    Parameters
    ----------
    scene : torchflow.viz.render.Scene
    cameras : list of Camera
    width, height : int
        Size in pixels of the strip holding all views.

    Returns
    -------
    (height, width, 3) uint8 ndarray
    """
    figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    view_width = width / len(cameras)
    aspect = view_width / height
    for j, camera in enumerate(cameras):
        ax = figure.add_axes([j / len(cameras), 0, 1 / len(cameras), 1])
        ax.set_axis_off()
        ax.set_xlim(-aspect, aspect)
        ax.set_ylim(-1, 1)
        _draw_view(ax, scene, camera)
    return figure_pixels(figure, width, height)[..., :3]


def figure_pixels(figure, width, height):
    """Draw ``figure`` on an Agg canvas; (height, width, 4) uint8 RGBA, exactly that size."""
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())
    # Figure sizes in inches can round a pixel away; pad or crop to the exact size.
    out = np.zeros((height, width, 4), dtype=np.uint8)
    h, w = min(height, image.shape[0]), min(width, image.shape[1])
    out[:h, :w] = image[:h, :w]
    return out


def colorbar_strip(scene, width, height):
    """The colour bar of ``scene.face_values`` on white, (height, width, 3) uint8."""
    figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    font_pt = max(8.0, height / 55)
    cax = figure.add_axes([0.2, 0.15, 0.16, 0.7])
    bar = figure.colorbar(ScalarMappable(Normalize(*scene.clim), scene.cmap), cax=cax)
    bar.ax.tick_params(labelsize=0.85 * font_pt)
    # The default formatter prints 0.00 for ranges such as 1e-4 (and an offset
    # text the narrow strip cuts off); three significant digits fit and stay exact.
    bar.ax.yaxis.set_major_formatter(FormatStrFormatter("%.3g"))
    if scene.colorbar_title:
        cax.set_title(scene.colorbar_title, fontsize=font_pt, pad=0.01 * height, loc="left")
    return figure_pixels(figure, width, height)[..., :3]


def title_strip(title, width, height):
    """``title`` centred on white, (height, width, 3) uint8."""
    figure = Figure(figsize=(width / _DPI, height / _DPI), dpi=_DPI, facecolor="white")
    figure.text(0.5, 0.45, title, ha="center", va="center", fontsize=0.45 * height * 72 / _DPI)
    return figure_pixels(figure, width, height)[..., :3]
