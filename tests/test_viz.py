"""torchflow.viz: renders (both backends), cameras, exports that parse back, plots."""
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from matplotlib.colors import ListedColormap
from matplotlib.image import imread

from torchflow import meshes
from torchflow.viz import (
    VIEWS,
    Camera,
    default_views,
    fit_camera,
    plot_error_curves,
    plot_series,
    plot_work_precision,
    pyvista_available,
    render,
    save_mesh_with_face_colors,
    save_polylines,
    save_vtk_polydata,
)

SIZE = (240, 180)
# Pure red lines, unlit in both backends, so line pixels can be counted.
RED = ListedColormap([(1.0, 0.0, 0.0)])


@pytest.fixture(scope="module")
def sphere():
    return meshes.icosphere(2)


def circles(mesh, n=12, step=0.05):
    """points[i] = vertices rotated about z by step * i: arcs of known circles, (n, |V|, 3)."""
    vertices = mesh.vertices
    angles = step * torch.arange(n, dtype=vertices.dtype)
    c, s = torch.cos(angles)[:, None], torch.sin(angles)[:, None]
    x, y, z = vertices.unbind(1)
    return torch.stack([c * x - s * y, s * x + c * y, z.expand(n, -1)], dim=-1)


def red_pixels(image):
    image = np.asarray(image).astype(int)
    return int(((image[..., 0] > 180) & (image[..., 1] < 90) & (image[..., 2] < 90)).sum())


def grey_fraction(image):
    image = np.asarray(image).astype(int)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return float(((abs(r - g) < 10) & (abs(g - b) < 14) & (r > 50) & (r < 235)).mean())


def not_white_fraction(image):
    return float((np.asarray(image) < 245).any(axis=-1).mean())


def backends():
    ok, reason = pyvista_available()
    return ["matplotlib", pytest.param("pyvista", marks=pytest.mark.skipif(not ok, reason=reason))]


@pytest.mark.parametrize("backend", backends())
def test_render_draws_mesh_and_lines(sphere, backend, tmp_path):
    path = tmp_path / "sub" / "sphere.png"
    image = render(sphere, circles(sphere), path=path, size=SIZE, backend=backend, line_cmap=RED, line_width=2)
    assert image.backend == backend
    assert image.shape == (SIZE[1], SIZE[0], 3) and image.dtype == np.uint8
    assert 0.25 < not_white_fraction(image) < 0.9
    assert grey_fraction(image) > 0.1, "shaded grey mesh pixels"
    assert red_pixels(image) > 200, "line pixels"
    written = imread(path)
    assert written.shape[:2] == (SIZE[1], SIZE[0])
    np.testing.assert_allclose(written[..., :3], np.asarray(image) / 255, atol=1 / 255)


@pytest.mark.parametrize("backend", backends())
def test_lines_behind_the_mesh_are_hidden(sphere, backend):
    points = circles(sphere)
    behind = points[:, sphere.vertices[:, 1] > 0.3]  # "front" looks along +y from y < 0
    in_front = points[:, sphere.vertices[:, 1] < -0.3]
    hidden = render(sphere, behind, camera="front", size=SIZE, backend=backend, line_cmap=RED, line_width=2)
    shown = render(sphere, in_front, camera="front", size=SIZE, backend=backend, line_cmap=RED, line_width=2)
    assert red_pixels(shown) > 200
    assert red_pixels(hidden) < 0.02 * red_pixels(shown)


@pytest.mark.parametrize("backend", backends())
def test_face_values_add_colour_bar(sphere, backend):
    values = sphere.face_centroids[:, 2]
    size = (360, 180)
    plain = render(sphere, size=size, backend=backend)
    coloured = render(sphere, face_values=values, size=size, backend=backend, colorbar_title="|v|")
    strip = slice(size[0] - 80, None)  # the colour bar's minimum width
    assert not_white_fraction(plain[:, strip]) < 0.01
    assert not_white_fraction(coloured[:, strip]) > 0.05
    bar_colours = np.unique(np.asarray(coloured[:, strip]).reshape(-1, 3), axis=0)
    assert len(bar_colours) > 30
    assert grey_fraction(coloured[:, : strip.start]) < 0.05, "faces take the colour map, not grey"


def test_sizes_views_and_camera_lists(sphere):
    odd = render(sphere, size=(237, 151), backend="matplotlib")
    assert odd.shape == (151, 237, 3)
    wide = render(sphere, circles(sphere), size=SIZE, views=3, backend="matplotlib")
    assert wide.shape == (SIZE[1], 3 * SIZE[0], 3)
    for k in range(3):
        assert not_white_fraction(wide[:, k * SIZE[0]:(k + 1) * SIZE[0]]) > 0.2
    listed = render(sphere, size=SIZE, camera=["top", (1, 2, 3)], backend="matplotlib")
    assert listed.shape == (SIZE[1], 2 * SIZE[0], 3)
    own = fit_camera(sphere.vertices, "side")
    assert render(sphere, size=SIZE, camera=own, backend="matplotlib").shape == (SIZE[1], SIZE[0], 3)


def test_auto_backend_and_flowlines_object(sphere):
    lines = SimpleNamespace(points=circles(sphere), times=torch.linspace(0, 1, 12), mesh=sphere)
    image = render(sphere, lines, size=SIZE, line_cmap=RED)
    assert image.backend == ("pyvista" if pyvista_available()[0] else "matplotlib")
    assert red_pixels(image) > 200


def test_max_lines_subsamples(sphere):
    all_lines = render(sphere, circles(sphere), size=SIZE, backend="matplotlib", line_cmap=RED)
    few = render(sphere, circles(sphere), size=SIZE, backend="matplotlib", line_cmap=RED, max_lines=5)
    assert 0 < red_pixels(few) < 0.2 * red_pixels(all_lines)


def test_bad_input_is_rejected(sphere):
    with pytest.raises(ValueError, match=r"face_values must have shape \(320,\)"):
        render(sphere, face_values=torch.ones(319), backend="matplotlib")
    with pytest.raises(ValueError, match=r"shape \(n, S, 3\)"):
        render(sphere, torch.zeros(5, 162, 2), backend="matplotlib")
    with pytest.raises(ValueError, match="at least 2 samples"):
        render(sphere, torch.zeros(1, 162, 3), backend="matplotlib")
    with pytest.raises(ValueError, match="backend must be one of"):
        render(sphere, backend="opengl")
    with pytest.raises(ValueError, match="unknown view 'diagonal'"):
        render(sphere, camera="diagonal", backend="matplotlib")
    with pytest.raises(ValueError, match="views=2 but 3 cameras"):
        render(sphere, camera=["top", "side", "front"], views=2, backend="matplotlib")
    with pytest.raises(ValueError, match=r"shape \(n, S, 3\)"):
        save_polylines("lines.ply", np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"use .ply, .obj or .vtk"):
        save_polylines("lines.stl", np.zeros((2, 3, 3)))


def test_fit_camera_frames_points_and_named_views(sphere):
    points = sphere.vertices.numpy()
    for view in VIEWS:
        camera = fit_camera(points, view, aspect=2.0)
        right, up, forward = camera.basis()
        relative = points - np.asarray(camera.position)
        depth = relative @ forward
        tan_half = np.tan(np.radians(camera.view_angle) / 2)
        assert (depth > 0).all()
        assert np.abs(relative @ up / depth).max() <= tan_half
        assert np.abs(relative @ right / depth).max() <= 2.0 * tan_half
    assert np.asarray(fit_camera(points, "front").position)[1] < -1
    assert np.asarray(fit_camera(points, "top", up_axis="y").position)[1] > 1
    assert len(default_views(6)) == 6 and default_views(2) == ["iso", "front"]
    with pytest.raises(ValueError, match="parallel"):
        Camera((0, 0, 5), (0, 0, 0), (0, 0, 1)).basis()


def read_ply(path):
    """Minimal PLY reader for the files written here: {element: structured array}."""
    with open(path, "rb") as handle:
        lines = []
        while not lines or lines[-1] != "end_header":
            lines.append(handle.readline().decode("ascii").strip())
        body = handle.read()
    binary = "binary_little_endian" in lines[1]
    types = {"float": "<f4", "int": "<i4", "uchar": "u1"}
    elements = []
    for line in lines:
        words = line.split()
        if words[0] == "element":
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property" and words[1] == "list":
            elements[-1][2].append(("n", types[words[2]]))
            elements[-1][2].append((words[4], types[words[3]], 3))
        elif words[0] == "property":
            elements[-1][2].append((words[2], types[words[1]]))
    out, offset = {}, 0
    rows = body.decode("ascii").split("\n") if not binary else None
    for name, count, fields in elements:
        dtype = np.dtype(fields)
        if binary:
            out[name] = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
            offset += count * dtype.itemsize
        else:
            table = np.loadtxt(rows[offset:offset + count], ndmin=2)
            offset += count
            out[name] = np.rec.fromarrays(_split_columns(table, dtype), dtype=dtype)
    return out


def _split_columns(table, dtype):
    columns, k = [], 0
    for name in dtype.names:
        width = int(np.prod(dtype[name].shape)) or 1
        columns.append(table[:, k:k + width].reshape((len(table),) + dtype[name].shape))
        k += width
    return columns


@pytest.mark.parametrize("binary", [False, True])
def test_polylines_ply_parses_back(sphere, tmp_path, binary):
    points = circles(sphere, n=7)
    path = save_polylines(tmp_path / "lines.ply", points, binary=binary)
    ply = read_ply(path)
    xyz = np.column_stack([ply["vertex"][c] for c in "xyz"])
    assert xyz.shape == (7 * 162, 3)
    edges = np.column_stack([ply["edge"]["vertex1"], ply["edge"]["vertex2"]]).astype(int)
    assert edges.shape == (162 * 6, 2)
    np.testing.assert_array_equal(edges[:, 1] - edges[:, 0], 1)
    # Every edge joins consecutive samples of one line: 2.5% of a turn about z apart.
    np.testing.assert_allclose(xyz[edges[:, 0], 2], xyz[edges[:, 1], 2], atol=1e-6)
    np.testing.assert_allclose(xyz[: 7], points[:, 0].numpy(), atol=1e-6)


def test_polylines_obj_parses_back(sphere, tmp_path):
    points = circles(sphere, n=5)
    path = save_polylines(tmp_path / "lines.obj", points)
    rows = [line.split() for line in path.read_text().splitlines() if line and not line.startswith("#")]
    vertices = np.array([r[1:] for r in rows if r[0] == "v"], dtype=float)
    lines = [np.array(r[1:], dtype=int) for r in rows if r[0] == "l"]
    assert vertices.shape == (5 * 162, 3) and len(lines) == 162
    np.testing.assert_allclose(vertices[lines[3] - 1], points[:, 3].numpy(), atol=1e-6)


def test_vtk_polydata_parses_back(sphere, tmp_path):
    points = circles(sphere, n=4)
    times = torch.tensor([0.0, 0.1, 0.2, 0.3])
    path = save_vtk_polydata(tmp_path / "lines.vtk", SimpleNamespace(points=points, times=times))
    words = path.read_text().split()
    n_points = int(words[words.index("POINTS") + 1])
    xyz = np.array(words[words.index("POINTS") + 3: words.index("POINTS") + 3 + 3 * n_points], float).reshape(-1, 3)
    at = words.index("LINES")
    n_lines, size = int(words[at + 1]), int(words[at + 2])
    cells = np.array(words[at + 3: at + 3 + size], int).reshape(n_lines, -1)
    assert n_points == 4 * 162 and n_lines == 162 and (cells[:, 0] == 4).all()
    np.testing.assert_allclose(xyz[cells[10, 1:]], points[:, 10].numpy(), atol=1e-12)
    time_at = words.index("default") + 1
    np.testing.assert_allclose(np.array(words[time_at: time_at + 4], float), times.numpy(), atol=1e-7)
    assert save_polylines(tmp_path / "same.vtk", SimpleNamespace(points=points, times=times)).read_text() == path.read_text()
    pv = pytest.importorskip("pyvista")
    read = pv.read(path)
    assert read.n_points == 4 * 162 and read.n_lines == 162


@pytest.mark.parametrize("binary", [False, True])
def test_mesh_with_face_colours(sphere, tmp_path, binary):
    values = sphere.face_centroids[:, 2]
    path = save_mesh_with_face_colors(tmp_path / "mesh.ply", sphere, values, "viridis", binary=binary)
    ply = read_ply(path)
    assert len(ply["vertex"]) == 162 and len(ply["face"]) == 320
    np.testing.assert_array_equal(np.asarray(ply["face"]["vertex_indices"]), sphere.faces.numpy())
    rgb = np.column_stack([ply["face"][c] for c in ("red", "green", "blue")]).astype(int)
    np.testing.assert_array_equal(rgb[int(values.argmin())], [68, 1, 84])  # viridis(0)
    np.testing.assert_array_equal(rgb[int(values.argmax())], [253, 231, 37])  # viridis(1)
    import trimesh

    loaded = trimesh.load(path, process=False)
    assert loaded.faces.shape == (320, 3)
    np.testing.assert_array_equal(loaded.visual.face_colors[:, :3], rgb)
    with pytest.raises(ValueError, match=r"face_values must have shape \(320,\)"):
        save_mesh_with_face_colors(tmp_path / "bad.ply", sphere, values[:-1])


def test_plots_write_pngs(tmp_path):
    thresholds = np.logspace(-5, -1, 30)
    curves = {"k=3": (thresholds, 100 * np.clip(np.log10(thresholds) + 4, 0, 1)),
              "k=4": (thresholds, 100 * np.clip(np.log10(thresholds) + 5, 0, 1))}
    rows = [("expm_multiply", 0.03, 4e-3), ("expm_multiply", 0.2, 1e-3),
            {"method": "dopri5", "time": 0.22, "error": 4e-4}, {"method": "dopri5", "time": 1.9, "error": 2e-4}]
    paths = [
        plot_error_curves(curves, tmp_path / "errors.png", title="E(e_th)"),
        plot_work_precision(rows, tmp_path / "work.png"),
        plot_series([642, 2562, 10242], {"scipy": [0.03, 0.09, 0.23], "krylov": [0.01, 0.02, np.nan]},
                    tmp_path / "series.png"),
    ]
    for path in paths:
        image = imread(path)
        assert image.ndim == 3 and image.shape[0] > 200
        assert (image[..., :3] < 0.9).any(axis=-1).mean() > 0.01
    with pytest.raises(ValueError, match="equal length"):
        plot_series([1, 2, 3], {"a": [1, 2]}, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="curves is empty"):
        plot_error_curves({}, tmp_path / "bad.png")


def test_auto_falls_back_to_matplotlib_when_vtk_fails(sphere, monkeypatch):
    import importlib

    import torchflow.viz._vtk as vtk_backend

    # The package exports the function render, which shadows the module's name.
    render_module = importlib.import_module("torchflow.viz.rendering")

    def broken(*args):
        raise RuntimeError("no OpenGL context")

    monkeypatch.setattr(render_module, "pyvista_available", lambda: (True, "pretend"))
    monkeypatch.setattr(vtk_backend, "draw_scene", broken)
    with pytest.warns(RuntimeWarning, match="falling back to matplotlib"):
        image = render(sphere, size=SIZE)
    assert image.backend == "matplotlib" and not_white_fraction(image) > 0.25
    with pytest.raises(RuntimeError, match="no OpenGL context"):
        render(sphere, size=SIZE, backend="pyvista")
    monkeypatch.setattr(render_module, "pyvista_available", lambda: (False, "pyvista is not installed"))
    with pytest.raises(RuntimeError, match="backend='pyvista' cannot render: pyvista is not installed"):
        render(sphere, size=SIZE, backend="pyvista")
    assert render(sphere, size=SIZE).backend == "matplotlib"


def test_title_gets_its_own_band(sphere):
    titled = render(sphere, size=(480, 360), title="Sphere |v|", backend="matplotlib")
    assert titled.shape == (360, 480, 3)
    band = 25  # 7% of the height
    assert (np.asarray(titled[:band]) < 100).any(axis=-1).sum() > 100, "title text"
    below = render(sphere, size=(480, 360 - band), backend="matplotlib")
    np.testing.assert_array_equal(titled[band:], below)


def test_line_colours_show_direction():
    from torchflow.viz.colors import line_colors

    times = np.linspace(0, 1, 9)
    plain = line_colors(times, None, over_face_colors=False)
    luminance = plain[:, :3] @ [0.299, 0.587, 0.114]
    assert (np.diff(luminance) > 0).all() and luminance[0] < 0.05 and (plain[:, 3] == 1).all()
    over = line_colors(times, None, over_face_colors=True)
    assert (over[:, :3] == 0).all() and (np.diff(over[:, 3]) > 0).all() and over[-1, 3] == 1
    np.testing.assert_allclose(line_colors(times, RED, False), np.tile([1, 0, 0, 1], (9, 1)))
