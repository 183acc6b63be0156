"""Flowlines and coloured meshes as files for ParaView, MeshLab or Blender.

Everything is written by hand with numpy: no VTK or trimesh is needed. Flowline
samples are numbered line by line: sample i of line s is point ``s * n + i``
(0-based), so each line's points are contiguous. PLY stores positions as float32,
VTK as double. Non-finite samples are written as they are ("nan"); drop those
lines first if a reader objects. Every file is written under a temporary name in the
same folder and renamed into place, so a failed write leaves nothing half-written.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .._files import atomic_open
from .arrays import as_points, to_index_array, to_numpy
from .colors import color_limits, colormap, face_colors


def _line_major(points):
    n, count, _ = points.shape
    return points.transpose(1, 0, 2).reshape(-1, 3), n, count


def _write_ply(path, elements, binary):
    """Write PLY ``elements``: a list of (name, count, structured array or None, header lines)."""
    header = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", "comment written by torchflow"]
    for name, count, _, properties in elements:
        header.append(f"element {name} {count}")
        header.extend(properties)
    header.append("end_header")
    with atomic_open(path, "wb") as handle:
        handle.write(("\n".join(header) + "\n").encode("ascii"))
        for _, _, data, _ in elements:
            if binary:
                handle.write(data.tobytes())
            else:
                columns = [data[field].reshape(len(data), -1) for field in data.dtype.names]
                formats = ["%.9g" if data.dtype[field].base.kind == "f" else "%d" for field in data.dtype.names]
                row_format = " ".join(fmt for fmt, column in zip(formats, columns) for _ in range(column.shape[1]))
                np.savetxt(handle, np.hstack([c.astype(np.float64) for c in columns]), fmt=row_format)


def _vertex_element(positions):
    data = np.empty(len(positions), dtype=[("xyz", "<f4", 3)])
    data["xyz"] = positions
    return "vertex", len(positions), data, ["property float x", "property float y", "property float z"]


def save_polylines(path, points, *, binary=False):
    """Write flowline samples as polylines, PLY, OBJ or VTK by the file suffix.

    Parameters
    ----------
    path : str or Path
        ``.ply``: vertices and an ``element edge`` (vertex1, vertex2) per segment.
        ``.obj``: ``v`` lines and one ``l`` element per flowline (1-based indices).
        ``.vtk``: :func:`save_vtk_polydata`.
    points : Flowlines-like or (n, S, 3) tensor or array
        ``points[i, s]`` is sample i of line s.
    binary : bool, default False
        Binary little-endian PLY (much smaller and faster for |V| ~ 1e5); OBJ is
        always text.

    Returns
    -------
    Path
        ``n * S`` points and ``S * (n - 1)`` segments are written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".vtk":
        return save_vtk_polydata(path, points)
    positions, n, count = _line_major(as_points(points)[0])
    if suffix == ".ply":
        starts = (n * np.arange(count)[:, None] + np.arange(n - 1)).reshape(-1)
        edges = np.empty(len(starts), dtype=[("v", "<i4", 2)])
        edges["v"] = np.column_stack([starts, starts + 1])
        _write_ply(path, [
            _vertex_element(positions),
            ("edge", len(edges), edges, ["property int vertex1", "property int vertex2"]),
        ], binary)
    elif suffix == ".obj":
        indices = 1 + np.arange(n * count).reshape(count, n)
        with atomic_open(path, "w", encoding="ascii") as handle:
            handle.write(f"# torchflow flowlines: {count} lines of {n} samples\n")
            np.savetxt(handle, positions, fmt="v %.9g %.9g %.9g")
            np.savetxt(handle, indices, fmt="l" + " %d" * n)
    else:
        raise ValueError(f"unsupported polyline format {path.suffix!r} (use .ply, .obj or .vtk): {path}")
    return path


def save_vtk_polydata(path, points, *, times=None):
    """Write flowline samples as a legacy ASCII VTK file (POLYDATA with LINES).

    Parameters
    ----------
    path : str or Path
        Usually ending in ``.vtk``; ParaView and VTK's ``vtkPolyDataReader`` read it.
    points : Flowlines-like or (n, S, 3) tensor or array
        ``points[i, s]`` is sample i of line s.
    times : (n,) tensor or array, optional
        Sample times, written as point data ``time``; taken from ``points.times``
        when a Flowlines-like object is given. Without either, the sample index
        is written.

    Returns
    -------
    Path
        The file holds ``n * S`` points and ``S`` lines of ``n`` points each.
    """
    path = Path(path)
    samples, own_times = as_points(points)
    if times is not None:
        times = to_numpy(times, "times").reshape(-1)
        if times.shape != (samples.shape[0],):
            raise ValueError(f"times must have shape ({samples.shape[0]},), got {times.shape}")
    else:
        times = own_times if own_times is not None else np.arange(samples.shape[0], dtype=np.float64)
    positions, n, count = _line_major(samples)
    connectivity = np.column_stack([np.full(count, n), np.arange(n * count).reshape(count, n)])
    with atomic_open(path, "w", encoding="ascii") as handle:
        handle.write("# vtk DataFile Version 3.0\ntorchflow flowlines\nASCII\nDATASET POLYDATA\n")
        handle.write(f"POINTS {n * count} double\n")
        np.savetxt(handle, positions, fmt="%.17g")
        handle.write(f"LINES {count} {count * (n + 1)}\n")
        np.savetxt(handle, connectivity, fmt="%d")
        handle.write(f"POINT_DATA {n * count}\nSCALARS time double 1\nLOOKUP_TABLE default\n")
        np.savetxt(handle, np.tile(times, count), fmt="%.17g")
    return path


def save_mesh_with_face_colors(path, mesh, face_values, cmap="viridis", *, clim=None, binary=False):
    """Write a mesh as PLY with one RGB colour per face from a face function.

    Parameters
    ----------
    path : str or Path
        Output ``.ply`` file.
    mesh : TriMesh
        Anything with ``.vertices`` (|V|, 3) and ``.faces`` (|F|, 3).
    face_values : (|F|,) tensor or array
        Mapped through ``cmap`` over ``clim``; NaN faces are grey.
    cmap : str or matplotlib Colormap, default "viridis"
    clim : (float, float), optional
        Value range of the colour map; default the finite min and max.
    binary : bool, default False
        Binary little-endian instead of ASCII.

    Returns
    -------
    Path
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"save_mesh_with_face_colors writes PLY; got {path.suffix!r}: {path}")
    vertices = to_numpy(mesh.vertices, "mesh.vertices")
    faces = to_index_array(mesh.faces)
    values = to_numpy(face_values, "face_values")
    if values.shape != (len(faces),):
        raise ValueError(f"face_values must have shape ({len(faces)},), one value per face, got {values.shape}")
    rgb = np.round(255 * face_colors(values, colormap(cmap), color_limits(values, clim)))
    data = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", 3), ("rgb", "u1", 3)])
    data["n"], data["v"], data["rgb"] = 3, faces, rgb
    _write_ply(path, [
        _vertex_element(vertices),
        ("face", len(faces), data, ["property list uchar int vertex_indices", "property uchar red",
                                    "property uchar green", "property uchar blue"]),
    ], binary)
    return path
