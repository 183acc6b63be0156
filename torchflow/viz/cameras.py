"""Pinhole cameras fitted to a point set, with named views.

Both rendering backends take the same :class:`Camera`, so a view looks the same in
VTK and in the matplotlib fallback.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Direction from the focal point towards the camera, and the camera's up vector, in
# a z-up frame. "front" looks along +y, so x runs to the right and z up.
VIEWS = {
    "front": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
    "back": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "side": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "bottom": ((0.0, 0.0, -1.0), (0.0, -1.0, 0.0)),
    "iso": ((1.0, -1.0, 0.8), (0.0, 0.0, 1.0)),
}

#: Views used, in this order, when ``render(views=k)`` is given no cameras (k <= 4).
DEFAULT_VIEW_ORDER = ("iso", "front", "side", "top")

# Rotations taking the z-up frame of VIEWS to a mesh whose up axis is another axis:
# for "y" (scans such as the Stanford bunny) z -> y, y -> -z.
_UP_FRAMES = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}

_FIT_SAMPLE = 20000


@dataclass(frozen=True)
class Camera:
    """A perspective camera.

    Parameters
    ----------
    position : (3,) tuple of float
        Eye position.
    focal_point : (3,) tuple of float
        Point looked at (the image centre).
    up : (3,) tuple of float
        Approximate up direction; made orthogonal to the viewing direction.
    view_angle : float, default 30.0
        Vertical field of view in degrees.
    """

    position: tuple
    focal_point: tuple
    up: tuple
    view_angle: float = 30.0

    def basis(self):
        """Orthonormal camera frame.

        Returns
        -------
        right, up, forward : (3,) float64 arrays
            ``forward`` points from the eye to the focal point; ``right`` and ``up``
            span the image plane (x to the right, y upwards).
        """
        forward = np.subtract(self.focal_point, self.position).astype(np.float64)
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, self.up)
        norm = np.linalg.norm(right)
        if norm < 1e-9:
            raise ValueError(f"camera up {self.up} is parallel to the viewing direction")
        right /= norm
        return right, np.cross(right, forward), forward


def view_direction(view, up_axis="z"):
    """Direction towards the camera and up vector of a named or explicit view.

    Parameters
    ----------
    view : str or (3,) array_like
        A key of :data:`VIEWS` or a direction from the object towards the camera.
    up_axis : {"z", "y"}, default "z"
        The object's up axis. Views, named or explicit, are read in a z-up frame
        and rotated to it (for "y": z -> y, y -> -z).

    Returns
    -------
    direction, up : (3,) float64 arrays
        Unit direction towards the camera, and an up vector not parallel to it.
    """
    if up_axis not in _UP_FRAMES:
        raise ValueError(f"up_axis must be one of {sorted(_UP_FRAMES)}, got {up_axis!r}")
    frame = _UP_FRAMES[up_axis]
    if isinstance(view, str):
        if view not in VIEWS:
            raise ValueError(f"unknown view {view!r}; named views are {sorted(VIEWS)}")
        direction, up = (np.asarray(a, dtype=np.float64) for a in VIEWS[view])
    else:
        direction = np.asarray(view, dtype=np.float64).reshape(-1)
        if direction.shape != (3,) or not np.isfinite(direction).all() or not direction.any():
            raise ValueError(f"a view direction must be a non-zero finite 3-vector, got {view!r}")
        up = np.array([0.0, 0.0, 1.0])
        if abs(direction @ up) > 0.99 * np.linalg.norm(direction):
            up = np.array([0.0, 1.0, 0.0])
    direction, up = frame @ direction, frame @ up
    return direction / np.linalg.norm(direction), up


def fit_camera(points, view="iso", *, aspect=4 / 3, up_axis="z", view_angle=30.0, margin=1.08):
    """A camera looking at the centre of ``points`` from ``view``, close enough to fill the image.

    Parameters
    ----------
    points : (N, 3) array_like
        What must be visible (mesh vertices, flowline samples); at most 20000 of them,
        evenly strided, are used for the fit.
    view : str or (3,) array_like, default "iso"
        Named view (``"front"``, ``"back"``, ``"side"``, ``"top"``, ``"bottom"``,
        ``"iso"``) or a direction from the object towards the camera.
    aspect : float, default 4/3
        Image width over height.
    up_axis : {"z", "y"}, default "z"
        The object's up axis.
    view_angle : float, default 30.0
        Vertical field of view in degrees.
    margin : float, default 1.08
        Extra room around the object (1 = touching the image border).

    Returns
    -------
    Camera
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) == 0:
        raise ValueError("cannot fit a camera to an empty (or all non-finite) point set")
    points = points[:: max(1, len(points) // _FIT_SAMPLE)]
    direction, up = view_direction(view, up_axis)
    center = 0.5 * (points.min(axis=0) + points.max(axis=0))
    # Place the eye on the line center + D * direction; a point at lateral offsets
    # (x, y) and height h towards the eye is inside the frustum iff
    # D >= h + |y| / tan(a/2) and D >= h + |x| / (aspect tan(a/2)).
    probe = Camera(tuple(center + direction), tuple(center), tuple(up), view_angle)
    right, up_ortho, _ = probe.basis()
    offsets = points - center
    x, y, h = offsets @ right, offsets @ up_ortho, offsets @ direction
    tan_half = math.tan(math.radians(view_angle) / 2) / margin
    distance = np.max(h + np.maximum(np.abs(y) / tan_half, np.abs(x) / (aspect * tan_half)))
    # Flat objects seen edge-on have ~zero extent; keep the eye off the object.
    distance = max(distance, 1e-6 + np.ptp(points, axis=0).max())
    return Camera(tuple(center + distance * direction), tuple(center), tuple(up_ortho), view_angle)


def default_views(k):
    """The views of ``render(views=k)``: named ones for k <= 4, else an orbit.

    Parameters
    ----------
    k : int
        Number of views, >= 1.

    Returns
    -------
    list of str or (3,) ndarray
        For k <= 4 the first k of :data:`DEFAULT_VIEW_ORDER`; beyond that k
        directions at the "iso" elevation, evenly spaced in azimuth about the up axis.
    """
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"views must be a positive integer, got {k!r}")
    if k <= len(DEFAULT_VIEW_ORDER):
        return list(DEFAULT_VIEW_ORDER[:k])
    iso = np.asarray(VIEWS["iso"][0])
    radius, height = np.hypot(iso[0], iso[1]), iso[2]
    start = math.atan2(iso[1], iso[0])
    angles = start + 2 * math.pi * np.arange(k) / k
    return [np.array([radius * math.cos(a), radius * math.sin(a), height]) for a in angles]
