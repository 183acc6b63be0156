"""Faults a careful user meets: file names, interrupted writes, malformed files, numbers at the
edge of a dtype, and inputs that look like other inputs. Each case names what it must give."""
import math
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
import trimesh

import torchflow
from helpers import REPOSITORY, random_tangent_field
from torchflow import TriMesh, flowlines, meshes
from torchflow._files import atomic_path
from torchflow.cli import main
from torchflow.geodesic import geodesic_distance
from torchflow.validation import MeshError, mesh_report


def leftovers(folder):
    """Hidden temporaries a writer left in ``folder``."""
    return sorted(name for name in os.listdir(folder) if name.startswith("."))


@pytest.fixture(scope="module")
def small_flow():
    mesh = meshes.icosphere(1)
    return flowlines(mesh, random_tangent_field(mesh), 0.1, 4)


# ----------------------------------------------------------------- names spelled otherwise
@pytest.mark.parametrize("name", ["lines.NPZ", "lines.Npz", "lines.npz"])
def test_an_archive_by_any_case_of_its_suffix_is_written_complete_in_place(tmp_path, small_flow, name):
    path = tmp_path / name
    path.write_bytes(b"an older file")
    small_flow.save(path)
    with np.load(path) as data:
        np.testing.assert_array_equal(data["points"], small_flow.points.numpy())
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("name", ["lines.PLY", "lines.Obj", "lines.VTK"])
def test_polylines_by_any_case_of_their_suffix(tmp_path, small_flow, name):
    small_flow.save(tmp_path / name)
    assert (tmp_path / name).stat().st_size > 0
    assert leftovers(tmp_path) == []


def test_a_writer_that_appends_its_own_suffix_is_refused_and_leaves_the_old_file(tmp_path):
    path = tmp_path / "table.dat"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="wrote to"):
        with atomic_path(path) as temporary:
            np.save(temporary, np.ones(3))  # numpy writes temporary + ".npy"
    assert path.read_bytes() == b"old"
    assert leftovers(tmp_path) == []


def test_the_program_saves_an_upper_case_archive_over_an_old_one(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "lines.NPZ").write_bytes(b"old")
    assert main(["demo", "--subdivisions", "1", "--out", "", "--save", "lines.NPZ", "--quiet"]) == 0
    with np.load(tmp_path / "lines.NPZ") as data:
        assert data["points"].shape == (30, 42, 3)
    assert leftovers(tmp_path) == []


def test_a_field_file_with_an_upper_case_suffix_is_read(tmp_path, capsys):
    mesh = meshes.icosphere(1)
    np.save(tmp_path / "v.npy", random_tangent_field(mesh).numpy())
    (tmp_path / "v.npy").rename(tmp_path / "v.NPY")
    mesh_file = tmp_path / "sphere.obj"
    mesh.to_trimesh().export(mesh_file)
    assert main(["flow", str(mesh_file), "--field", str(tmp_path / "v.NPY"), "--out", "", "--quiet"]) == 0


# ----------------------------------------------------------------- interrupted writes
_INTERRUPTED = textwrap.dedent(
    """
    import os, signal, sys, time
    import numpy as np
    from torchflow import cli

    def interrupted_write(file, **arrays):
        file.write(b"PK half an archive")
        os.kill(os.getpid(), getattr(signal, os.environ["STOP_WITH"]))
        time.sleep(30)  # the signal must end the write long before this

    np.savez_compressed = interrupted_write
    status = cli.main(["demo", "--subdivisions", "1", "--out", "", "--save", "kept.npz", "--quiet"])
    sys.exit(status)
    """
)


@pytest.mark.parametrize("name", ["SIGTERM", "SIGHUP", "SIGINT"])
def test_a_termination_signal_during_a_save_keeps_the_old_file_and_says_so_in_one_line(tmp_path, name):
    (tmp_path / "kept.npz").write_bytes(b"the old archive")
    environment = dict(os.environ, STOP_WITH=name, PYTHONPATH=str(REPOSITORY))
    run = subprocess.run([sys.executable, "-c", _INTERRUPTED], cwd=tmp_path, env=environment,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 128 + getattr(signal, name), run.stderr
    assert run.stderr.strip().splitlines() == [f"torchflow demo: stopped by {name}; no partial file was left behind"]
    assert (tmp_path / "kept.npz").read_bytes() == b"the old archive"
    assert leftovers(tmp_path) == []


def test_the_program_restores_the_signal_handlers_it_found(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    previous = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # as under nohup
    try:
        assert main(["demo", "--subdivisions", "0", "--out", "", "--quiet"]) == 0
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    finally:
        signal.signal(signal.SIGHUP, previous)


# ----------------------------------------------------------------- malformed files
PLY_WITHOUT_Y = b"""ply
format ascii 1.0
element vertex 3
property float x
property float z
element face 1
property list uchar int vertex_indices
end_header
0 0
1 0
0 1
3 0 1 2
"""


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("noy.ply", PLY_WITHOUT_Y, r"no 'y' property"),
        ("junk.ply", b"ply\nformat ascii 1.0\nelement vertex 2\nend_header\n\x00\xff", "not a readable PLY mesh"),
        ("junk.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0\n", "not a readable STL mesh|no triangles"),
        ("short.obj", b"v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", r"short.obj:1: a vertex needs 3 coordinates"),
        ("words.obj", b"v 0 0 0\nv 1 0 0\nv zero 1 0\nf 1 2 3\n", r"words.obj:3: could not convert"),
        ("words.off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 x 2\n", r"words.off:6: invalid literal"),
        ("negative.off", b"OFF\n-3 1 0\n", "counts cannot be negative"),
    ],
)
def test_a_malformed_file_is_a_mesh_error_naming_it(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(MeshError, match=message):
        TriMesh.load(path)


HUGE_OBJ = "v 0 0 0\nv 1e100 0 0\nv 0 1e100 0\nv 0 0 1e100\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def test_coordinates_whose_squares_overflow_are_named_by_info_and_refused_by_flow(tmp_path, capsys):
    path = tmp_path / "huge.obj"
    path.write_text(HUGE_OBJ)
    with pytest.raises(MeshError, match="too large for float64"):
        TriMesh.load(path)
    mesh = TriMesh.load(path, validate=False)
    assert "too large for float64" in str(mesh_report(mesh.vertices, mesh.faces))
    assert main(["info", str(path)]) == 0
    assert "defects: the mesh is too large for float64" in capsys.readouterr().out
    assert main(["flow", str(path), "--out", "", "--quiet"]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "too large for float64" in error[0]


def test_an_unknown_matplotlib_backend_is_one_line(tmp_path):
    environment = dict(os.environ, MPLBACKEND="no-such-backend", PYTHONPATH=str(REPOSITORY))
    run = subprocess.run([sys.executable, "-m", "torchflow", "demo", "--subdivisions", "0", "--quiet"],
                         cwd=tmp_path, env=environment, capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert len(run.stderr.strip().splitlines()) == 1 and "MPLBACKEND='no-such-backend'" in run.stderr
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("value", ["1e300", "inf", "0"])
def test_a_memory_limit_out_of_range_is_one_line(value, capsys):
    with pytest.raises(SystemExit) as stop:
        main(["demo", "--subdivisions", "0", "--out", "", "--max-memory", value])
    assert stop.value.code == 2
    assert "--max-memory" in capsys.readouterr().err


@pytest.mark.parametrize("build", [
    lambda mesh: TriMesh(mesh.vertices, mesh.faces, device="meta"),
    lambda mesh: TriMesh(mesh.vertices.to("meta"), mesh.faces),
    lambda mesh: mesh.to("meta"),
], ids=["device argument", "meta vertices", "to"])
def test_a_meta_mesh_is_refused_in_words(build):
    with pytest.raises(MeshError, match="meta tensors hold no values"):
        build(meshes.icosphere(0))


# ----------------------------------------------------------------- numbers at the edge
@pytest.mark.parametrize("scale", [1e-9, 1.0, 1e9])
def test_stl_merging_is_relative_to_the_mesh_size(tmp_path, scale):
    sphere = meshes.icosphere(2)
    path = tmp_path / "sphere.stl"
    trimesh.Trimesh(sphere.vertices.numpy() * scale, sphere.faces.numpy(), process=False).export(path)
    loaded = TriMesh.load(path)
    assert (loaded.n_vertices, loaded.n_faces) == (sphere.n_vertices, sphere.n_faces)
    torch.testing.assert_close(loaded.total_area / scale**2, sphere.total_area, rtol=1e-6, atol=0)


# ----------------------------------------------------------------- inputs that look like others
def test_a_boolean_mask_of_sources_selects_the_vertices_where_it_is_true():
    mesh = meshes.icosphere(1)
    mask = torch.zeros(mesh.n_vertices, dtype=torch.bool)
    mask[[3, 17]] = True
    torch.testing.assert_close(geodesic_distance(mesh, mask, method="heat"),
                               geodesic_distance(mesh, [3, 17], method="heat"))
    assert geodesic_distance(mesh, np.array([np.int32(3), np.int32(17)]), method="heat").equal(
        geodesic_distance(mesh, [3, 17], method="heat"))


@pytest.mark.parametrize("sources, error, message", [
    (2.7, TypeError, "would be truncated"),
    ([0.0, 1.0], TypeError, "would be truncated"),
    (None, TypeError, "NoneType"),
    (True, TypeError, "single bool"),
    (torch.zeros(5, dtype=torch.bool), ValueError, r"one entry per vertex, shape \(42,\)"),
    ([[0, 1]], ValueError, "1-D"),
    ("0", TypeError, "str"),
])
def test_sources_that_are_not_ids_or_a_mask_are_refused(sources, error, message):
    with pytest.raises(error, match=message):
        geodesic_distance(meshes.icosphere(1), sources, method="heat")


def test_two_numpy_integers_as_trace_seeds_are_two_vertices():
    mesh = meshes.icosphere(1)
    v = random_tangent_field(mesh)
    traced = torchflow.trace(mesh, v, (np.int64(0), np.int64(5)), max_steps=3)
    assert traced.n_seeds == 2
    torch.testing.assert_close(traced.points[:, 0], mesh.vertices[[0, 5]])
    mask = torch.zeros(mesh.n_vertices, dtype=torch.bool)
    mask[[0, 5]] = True
    torch.testing.assert_close(torchflow.trace(mesh, v, mask, max_steps=3).points, traced.points)


@pytest.mark.parametrize("seeds, error", [(None, TypeError), ([0.5, 1.0], TypeError), ("abc", TypeError)])
def test_trace_seeds_that_are_not_ids_are_refused(seeds, error):
    mesh = meshes.icosphere(1)
    with pytest.raises(error, match="vertex seeds"):
        torchflow.trace(mesh, random_tangent_field(mesh), seeds)


# ----------------------------------------------------------------- checkpoints of results and meshes
@pytest.mark.parametrize("scheme", ["thesis", "stable"])
def test_a_saved_result_loads_with_weights_only_and_the_documented_classes(tmp_path, scheme):
    from torchflow.flow import SAFE_GLOBALS

    mesh = meshes.icosphere(1)
    result = flowlines(mesh, random_tangent_field(mesh), 0.1, 3, scheme=scheme)
    torch.save(result, tmp_path / "result.pt")
    with pytest.raises(Exception, match="weights_only"):
        torch.load(tmp_path / "result.pt")
    with torch.serialization.safe_globals(SAFE_GLOBALS):
        loaded = torch.load(tmp_path / "result.pt")
    assert loaded.points.equal(result.points) and loaded.scheme == result.scheme
    torch.testing.assert_close(loaded.mesh.face_areas, mesh.face_areas)


def test_a_mesh_pickles_without_its_cache_whatever_the_cache_holds(tmp_path):
    mesh = meshes.icosphere(1)
    geodesic_distance(mesh, 0, method="heat")  # caches a sparse factorisation, which cannot be pickled
    torch.save(mesh, tmp_path / "mesh.pt")
    with torch.serialization.safe_globals([TriMesh]):
        loaded = torch.load(tmp_path / "mesh.pt")
    assert loaded.vertices.equal(mesh.vertices) and loaded.faces.equal(mesh.faces)
    torch.testing.assert_close(geodesic_distance(loaded, 0, method="heat"), geodesic_distance(mesh, 0, method="heat"))


# ----------------------------------------------------------------- aliasing
@pytest.mark.parametrize("scheme", ["thesis", "stable", "auto"])
def test_an_out_buffer_holding_the_mesh_vertices_is_refused_and_the_mesh_kept(scheme):
    sphere = meshes.icosphere(1)
    buffer = torch.zeros(3, sphere.n_vertices, 3, dtype=torch.float64)
    buffer[1] = sphere.vertices
    mesh = TriMesh(buffer[1], sphere.faces)  # the mesh's vertices are a slice of the buffer
    before = mesh.vertices.clone()
    with pytest.raises(ValueError, match="out shares memory with the mesh's vertices"):
        flowlines(mesh, random_tangent_field(mesh), 0.1, 3, out=buffer, scheme=scheme)
    assert mesh.vertices.equal(before)


def test_an_infinite_memory_limit_means_no_limit():
    from torchflow.expm.memory import check_solve_memory

    A = torch.eye(50, dtype=torch.float64).to_sparse_csr()
    B = torch.ones(50, 2, dtype=torch.float64)
    check_solve_memory(50, 2, 4, torch.float64, torch.device("cpu"), method="krylov",
                       options={"max_memory": float("inf")}, limit=float("inf"))
    torch.testing.assert_close(torchflow.expm_multiply(A, B, 1.0, max_memory=float("inf")), math.e * B)


# ----------------------------------------------------------------- work without end is refused
ROTATION = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64)


@pytest.mark.parametrize("A, t, method, message", [
    (ROTATION, 1e30, "taylor", "substeps"),
    (ROTATION, 1e308, "taylor", "beyond what method='taylor'"),
    (ROTATION, 1e308, "dense", "beyond floating point"),
    (-torch.eye(2, dtype=torch.float64), 1e6, "ode", "explicit integrator"),
    (torch.eye(2, dtype=torch.float64), 10**309, "krylov", "t must be finite"),
])
def test_a_product_t_norm_beyond_what_a_method_can_take_is_a_value_error(A, t, method, message):
    with pytest.raises(ValueError, match=message):
        torchflow.expm_multiply(A, torch.ones(2, dtype=torch.float64), t, method=method)


@pytest.mark.parametrize("t, n, error, message", [
    (0.3, math.inf, TypeError, "n must be an integer"),
    (1e308, None, ValueError, "give n"),
    (10**309, 2, ValueError, "t must be finite"),
])
def test_grids_no_machine_could_hold_are_refused(t, n, error, message):
    mesh = meshes.icosphere(0)
    with pytest.raises(error, match=message):
        flowlines(mesh, random_tangent_field(mesh), t, n)


def test_a_time_beyond_a_float32_mesh_range_is_refused():
    mesh = meshes.icosphere(1).to(dtype=torch.float32)
    with pytest.raises(ValueError, match="beyond the range of the mesh's torch.float32"):
        flowlines(mesh, random_tangent_field(mesh), 1e308, 2)


def test_the_longest_name_a_folder_holds_can_be_saved(tmp_path, small_flow):
    name = "x" * (255 - len(".npz")) + ".npz"
    small_flow.save(tmp_path / name)
    assert os.listdir(tmp_path) == [name]


@pytest.mark.parametrize("layout", ["coo", "csr"])
def test_sparse_fields_and_seeds_are_refused_in_words(layout):
    mesh = meshes.icosphere(0)
    v = random_tangent_field(mesh)
    sparse = (lambda x: x.to_sparse()) if layout == "coo" else (lambda x: x.to_sparse_csr())
    with pytest.raises(TypeError, match="dense tensor"):
        flowlines(mesh, sparse(v), 0.1, 2)
    with pytest.raises(TypeError, match="dense tensor"):
        torchflow.trace(mesh, sparse(v), [0])
    with pytest.raises(TypeError, match="dense tensor"):
        TriMesh(sparse(mesh.vertices), mesh.faces)
