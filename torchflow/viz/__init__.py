"""Pictures and files for flowlines: headless renders, experiment plots, exports.

``render`` draws a mesh, a face function and flowlines with VTK (pyvista,
off-screen) or a matplotlib fallback; ``plots`` draws the experiments' curves;
``export`` writes flowlines and coloured meshes for ParaView, MeshLab or Blender.
"""
from .cameras import DEFAULT_VIEW_ORDER, VIEWS, Camera, default_views, fit_camera
from .export import save_mesh_with_face_colors, save_polylines, save_vtk_polydata
from .plots import plot_error_curves, plot_series, plot_work_precision
from .rendering import DEFAULT_MAX_LINES, RenderedImage, pyvista_available, render

__all__ = [
    "DEFAULT_MAX_LINES",
    "DEFAULT_VIEW_ORDER",
    "VIEWS",
    "Camera",
    "RenderedImage",
    "default_views",
    "fit_camera",
    "plot_error_curves",
    "plot_series",
    "plot_work_precision",
    "pyvista_available",
    "render",
    "save_mesh_with_face_colors",
    "save_polylines",
    "save_vtk_polydata",
]
