"""VTK backend through pyvista, off-screen: the 3D views only (annotations are matplotlib's)."""
from __future__ import annotations

import numpy as np

from .colors import NAN_COLOR


def _surface(pv, scene):
    cells = np.column_stack([np.full(len(scene.faces), 3), scene.faces]).ravel()
    surface = pv.PolyData(scene.vertices, cells)
    if scene.face_values is not None:
        surface.cell_data["value"] = scene.face_values
    return surface


def _polylines(pv, scene):
    n, count, _ = scene.lines.shape
    # Line-major point order: line s owns points s*n ... s*n + n - 1.
    points = scene.lines.transpose(1, 0, 2).reshape(-1, 3)
    starts = n * np.arange(count)
    cells = np.column_stack([np.full(count, n), starts[:, None] + np.arange(n)]).ravel()
    polylines = pv.PolyData(points, lines=cells)
    polylines.point_data["rgba"] = np.tile(np.round(255 * scene.line_rgba).astype(np.uint8), (count, 1))
    return polylines


def draw_scene(scene, cameras, width, height):
    """Render ``scene`` from each camera side by side; see :func:`torchflow.viz._mpl.draw_scene`."""
    import pyvista as pv

    plotter = pv.Plotter(off_screen=True, window_size=(width, height), shape=(1, len(cameras)), border=False)
    try:
        plotter.set_background("white")
        surface = _surface(pv, scene)
        polylines = None if scene.lines is None else _polylines(pv, scene)
        for j, camera in enumerate(cameras):
            plotter.subplot(0, j)
            # Some ambient light keeps faces turned away from the lights readable,
            # as in the matplotlib backend's headlight shading.
            look = dict(smooth_shading=False, ambient=0.2, diffuse=0.8)
            if scene.face_values is None:
                actor = plotter.add_mesh(surface, color=scene.face_rgb[0], **look)
            else:
                actor = plotter.add_mesh(surface, scalars="value", preference="cell", cmap=scene.cmap,
                                         clim=scene.clim, nan_color=NAN_COLOR, show_scalar_bar=False, **look)
            # Push polygons back in depth so lines on the surface win the z-test.
            actor.mapper.SetResolveCoincidentTopologyToPolygonOffset()
            if polylines is not None:
                plotter.add_mesh(polylines, scalars="rgba", rgba=True, line_width=scene.line_width, lighting=False,
                                 show_scalar_bar=False)
            plotter.camera.position = camera.position
            plotter.camera.focal_point = camera.focal_point
            plotter.camera.up = camera.up
            plotter.camera.view_angle = camera.view_angle
            plotter.renderer.ResetCameraClippingRange()
        return plotter.screenshot(return_img=True)[..., :3]
    finally:
        plotter.close()
