"""Tensors and arrays in, numpy out: what the pictures and files read (on the host, float64)."""
import numpy as np


def to_numpy(array, name):
    if hasattr(array, "detach"):
        array = array.detach().cpu().numpy()
    try:
        return np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name} must be a numeric tensor or array, got {type(array).__name__}") from error


def to_index_array(faces):
    """(|F|, 3) int64 numpy array from a tensor or array of face indices."""
    if hasattr(faces, "detach"):
        faces = faces.detach().cpu().numpy()
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an integer (|F|, 3) array, got {faces.dtype} {faces.shape}")
    return faces.astype(np.int64, copy=False)


def as_points(flowlines):
    """Flowline samples and times as numpy arrays.

    Parameters
    ----------
    flowlines : Flowlines-like or (n, S, 3) tensor or array
        Anything with a ``.points`` attribute (and optionally ``.times``), or the
        samples themselves: ``points[i, s]`` is sample i of line s.

    Returns
    -------
    points : (n, S, 3) float64 ndarray
    times : (n,) float64 ndarray or None
    """
    times = None
    if hasattr(flowlines, "points"):
        times = getattr(flowlines, "times", None)
        flowlines = flowlines.points
    points = to_numpy(flowlines, "flowline points")
    if points.ndim != 3 or points.shape[2] != 3:
        raise ValueError(f"flowline points must have shape (n, S, 3) (n samples of S lines), got {points.shape}")
    if points.shape[0] < 2:
        raise ValueError(f"flowlines need at least 2 samples per line to draw, got n={points.shape[0]}")
    if times is not None:
        times = to_numpy(times, "flowline times").reshape(-1)
        if times.shape != (points.shape[0],):
            raise ValueError(f"flowline times must have shape ({points.shape[0]},), got {times.shape}")
    return points, times
