"""Bad input, as a new user would give it: a clear one-line error, no garbage, no file destroyed.

One table per class of bad input (API and command line). Every case asserts the exception
type or exit status, a one-line message naming the problem, that no output file is left
behind, and that the input files are unchanged.
"""
import errno
import importlib
import math
import warnings

import numpy as np
import pytest
import torch

import torchflow as tf
from helpers import shared_mesh_path
from torchflow import MeshError, TriMesh, fields, meshes
from torchflow.cli import main
from torchflow.expm.memory import SolveMemoryError, check_solve_memory, working_blocks


def one_line(text):
    text = str(text).strip()
    return len(text.splitlines()) == 1 and "Traceback" not in text


def snapshot(folder):
    """{name: bytes} of every file under ``folder`` (hidden temporaries included)."""
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------- API: times
EYE = torch.eye(4, dtype=torch.float64)
ONES = torch.ones(4, 2, dtype=torch.float64)


@pytest.mark.parametrize(
    "t, error, words",
    [
        (float("nan"), ValueError, "finite"),
        (float("inf"), ValueError, "finite"),
        (-math.inf, ValueError, "finite"),
        (np.float64("nan"), ValueError, "finite"),
        ("01", TypeError, "str"),
        (b"01", TypeError, "bytes"),
        ([0.0, "1"], TypeError, "real number"),
        ([0.0, float("nan")], ValueError, "NaN or inf"),
        (np.zeros((2, 2)), ValueError, "1-D"),
        ([0.0, 1.0, 1.0], ValueError, "strictly monotone"),
        (True, TypeError, "bool"),
    ],
)
def test_expm_multiply_refuses_bad_times(t, error, words):
    with pytest.raises(error, match=words) as raised:
        tf.expm_multiply(EYE, ONES, t)
    assert one_line(raised.value) and "t" in str(raised.value)


def test_good_scalar_times_still_work():
    for t in (0.5, 1, np.float32(0.5), np.array(0.5), torch.tensor(0.5, dtype=torch.float64)):
        torch.testing.assert_close(tf.expm_multiply(EYE, ONES, t), math.exp(float(t)) * ONES)
    torch.testing.assert_close(tf.expm_multiply(EYE, ONES, [0, torch.tensor(1.0, dtype=torch.float64)])[1], math.e * ONES)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_overflow_warning_suggests_float64_only_on_float32(dtype):
    A = 1000.0 * torch.eye(3, dtype=dtype)  # exp(1000) overflows both dtypes
    with pytest.warns(tf.expm.ExpmOverflowWarning) as caught:
        tf.expm_multiply(A, torch.ones(3, dtype=dtype), 1.0)
    message = str(caught[0].message)
    assert ("Use float64" in message) == (dtype == torch.float32) and one_line(message)


# ---------------------------------------------------------------------------- API: memory
def test_memory_estimate_is_output_plus_krylov_basis():
    n, k, times = 1000, 3, 7
    expected = (times + 129) * n * k * 8  # default m_max 128: 129 blocks
    assert check_solve_memory(n, k, times, torch.float64, "cpu") == expected
    assert working_blocks("krylov", 50, k, torch.float64, "cpu") == 51  # capped at n + 1
    assert working_blocks("krylov", n, k, torch.float64, "cpu", {"orth": "full"}) == 33
    assert check_solve_memory(n, k, times, torch.float64, "cpu", output_dtype=torch.float32) == expected - times * n * k * 4
    with pytest.raises(SolveMemoryError, match="limit of 100 kB") as raised:
        check_solve_memory(n, k, times, torch.float32, "cpu", limit=1e5)
    assert one_line(raised.value) and str(raised.value).endswith("use fewer sample times or a smaller max_memory (a smaller basis)")


def test_flowlines_refuse_a_grid_too_large_before_allocating_it():
    mesh = meshes.icosphere(1)
    v = fields.random_lb_field(mesh, k=5, seed=0)
    with pytest.raises(MemoryError, match=r"needs about 1.01e\+05 GB \(100000000000 output times x 42 x 3") as raised:
        tf.flowlines(mesh, v, 0.1, 10**11)
    assert isinstance(raised.value, SolveMemoryError) and one_line(raised.value)


def test_expm_multiply_checks_memory_against_the_device(monkeypatch):
    import torchflow.expm.memory as memory
    from torchflow.expm import workspace

    monkeypatch.setattr(memory, "available_memory", lambda device: 10**5)  # a device with 100 kB free
    # A basis pooled by an earlier test counts as available too (memory._automatic_budget).
    monkeypatch.setattr(workspace, "_POOL", {})
    monkeypatch.setattr(memory, "SMALL_SOLVE", 0)
    with pytest.raises(SolveMemoryError, match="more than the 100 kB available on cpu") as raised:
        tf.expm_multiply(EYE, ONES, torch.linspace(0, 1, 2000, dtype=torch.float64))
    assert one_line(raised.value)
    tf.expm_multiply(EYE, ONES, torch.linspace(0, 1, 100, dtype=torch.float64))  # 100 · 64 B + basis fits


# ---------------------------------------------------------------------------- API: mesh files
TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"
OFF_TRIANGLE = "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n"


@pytest.mark.parametrize(
    "name, content, error, words",
    [
        ("empty.off", "", MeshError, "empty file"),
        ("header.off", "OFF\n", MeshError, "no vertex and face counts"),
        ("counts.off", "OFF\nthree 1 0\n", MeshError, "vertex and face counts"),
        ("short.off", "OFF\n3 5 0\n0 0 0\n", MeshError, "file is shorter"),
        ("two.off", OFF_TRIANGLE + "2 0 1\n", MeshError, "two.off:6: a face needs at least 3 corners, got 2"),
        ("index.off", OFF_TRIANGLE + "3 0 1 3\n", MeshError, "index.off:6: vertex index 3 is out of range"),
        ("seven.obj", TRIANGLE + "f 1 2 7\n", MeshError, "seven.obj:4: vertex index 7 is out of range"),
        ("zero.obj", TRIANGLE + "f 0 1 2\nv 1 1 1\n", MeshError, "zero.obj:4: vertex index 0 is out of range"),
        ("minus.obj", TRIANGLE + "f -1 -2 -4\n", MeshError, "minus.obj:4: vertex index -4 is out of range"),
        ("line.obj", TRIANGLE + "f 1 2\n", MeshError, "line.obj:4: a face needs at least 3 corners"),
        ("folder.obj", None, IsADirectoryError, "is a folder"),
        ("absent.obj", False, FileNotFoundError, "not found"),
    ],
)
def test_bad_mesh_files_name_the_problem(tmp_path, name, content, error, words):
    path = tmp_path / name
    if content is None:
        path.mkdir()
    elif content is not False:
        path.write_text(content)
    before = snapshot(tmp_path)
    with pytest.raises(error, match=words) as raised:
        TriMesh.load(path)
    assert one_line(raised.value) and snapshot(tmp_path) == before


def test_stl_corners_are_merged_and_flow_like_the_original(tmp_path):
    mesh = meshes.icosphere(2)
    path = tmp_path / "sphere.stl"
    mesh.to_trimesh().export(path)
    loaded = TriMesh.load(path)
    assert (loaded.n_vertices, loaded.n_components, loaded.is_closed) == (mesh.n_vertices, 1, True)
    assert "merged its 960 triangle corners into 162 vertices" in loaded.load_notes[0]


# ---------------------------------------------------------------------------- API: mesh values
@pytest.mark.parametrize(
    "scale, dtype, words",
    [
        (1e12, torch.float32, "too large for float32.*or use float64"),
        (1e-12, torch.float32, "too small for float32.*or use float64"),
        (1e160, torch.float64, "too large for float64.*rescale"),
        (1e-90, torch.float64, "too small for float64.*rescale"),
    ],
)
def test_meshes_outside_the_dtype_range_are_refused(scale, dtype, words):
    sphere = meshes.icosphere(2)
    with pytest.raises(MeshError, match=words) as raised:
        TriMesh((sphere.vertices * scale).to(dtype), sphere.faces)
    assert one_line(raised.value)


@pytest.mark.parametrize("scale", [1e8, 1e-8])
def test_float32_meshes_inside_the_range_flow_like_float64(scale):
    """The accepted range is one where float32 really works: same flowlines as float64, scaled."""
    sphere = meshes.icosphere(2)
    small = TriMesh((sphere.vertices * scale).to(torch.float32), sphere.faces)
    v64 = fields.normalize(sphere, fields.rotate(sphere, fields.gradient(sphere, sphere.vertices[:, 2])))[0]
    v32 = fields.normalize(small, fields.rotate(small, fields.gradient(small, small.vertices[:, 2])))[0]
    t = 0.1 * sphere.characteristic_length
    reference = tf.flowlines(sphere, v64, t).points[-1]
    scaled = tf.flowlines(small, v32, t * scale).points[-1].double() / scale
    assert float((scaled - reference).abs().max()) < 1e-4


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
@pytest.mark.parametrize("device, words", [("cuda", "no CUDA device"), ("cuda:1", "no CUDA device"), ("gpu7", "torch device")])
def test_unavailable_devices_are_named(device, words):
    sphere = meshes.icosphere(1)
    with pytest.raises(ValueError, match=words) as raised:
        TriMesh(sphere.vertices, sphere.faces, device=device)
    assert one_line(raised.value)
    with pytest.raises(ValueError, match=words):
        sphere.to(device)


# ---------------------------------------------------------------------------- API: fields
def _bad_fields(mesh):
    normals = mesh.face_normals
    return {
        "zero": (torch.zeros_like(normals), {}, "zero field"),
        "normal": (normals.clone(), {}, "below rounding"),
        "projected normal": (fields.project(mesh, 3.0 * normals), {"reference": 3.0}, "below rounding"),
        "NaN": (torch.full_like(normals, math.nan), {}, "NaN or inf"),
    }


@pytest.mark.parametrize("case", ["zero", "normal", "projected normal", "NaN"])
def test_fields_with_nothing_to_flow_are_not_normalized(case):
    mesh = meshes.icosphere(2)
    v, options, words = _bad_fields(mesh)[case]
    with pytest.raises(ValueError, match=words) as raised:
        fields.normalize(mesh, v, **options)
    assert one_line(raised.value)


def test_gradient_of_a_constant_on_a_tilted_plane_is_refused():
    """z = 5 + rounding on a grid: the gradient is ~1e-15, pure noise of the coordinates."""
    grid = meshes.grid(6, 6)
    lifted = grid.with_vertices(grid.vertices + torch.tensor([0.0, 0.0, 5.0], dtype=torch.float64))
    z = lifted.vertices[:, 2] + 1e-15 * torch.randn(lifted.n_vertices, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    v = fields.gradient(lifted, z)
    assert 0 < float(fields.norm(lifted, v).mean()) < 1e-13
    with pytest.raises(ValueError, match="below rounding"):
        fields.normalize(lifted, v, reference=float(z.abs().max()) / lifted.mean_edge_length)
    real = fields.gradient(lifted, lifted.vertices[:, 0])  # a true field passes, scaled to unit mean norm
    torch.testing.assert_close(float(fields.norm(lifted, fields.normalize(lifted, real, reference=5.0)[0]).mean()), 1.0)


# ---------------------------------------------------------------------------- API: failed writes
def _disk_full(*args, **kwargs):
    target = args[0]
    if hasattr(target, "write"):
        target.write(b"partial")  # a partial file, as a full disk leaves it
    else:
        with open(target, "wb") as handle:
            handle.write(b"partial")
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("name", ["lines.npz", "lines.ply", "lines.obj", "lines.vtk", "picture.png"])
def test_a_failed_write_leaves_no_file_and_keeps_the_old_one(tmp_path, monkeypatch, name):
    import matplotlib.image

    mesh = meshes.icosphere(1)
    lines = tf.flowlines(mesh, fields.random_lb_field(mesh, k=5, seed=0), 0.1, 3)
    path = tmp_path / name
    path.write_bytes(b"the old file")
    monkeypatch.setattr(np, "savez_compressed", _disk_full)
    monkeypatch.setattr(np, "savetxt", lambda handle, *a, **k: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left on device")))
    monkeypatch.setattr(matplotlib.image, "imsave", _disk_full)
    with pytest.raises(OSError, match="No space left"):
        if name.endswith(".png"):
            from torchflow.viz.rendering import _write_png

            _write_png(path, np.zeros((4, 4, 3), dtype=np.uint8))
        else:
            lines.save(path)
    assert snapshot(tmp_path) == {path.relative_to(tmp_path): b"the old file"}


# ---------------------------------------------------------------------------- command line
def run_cli(argv, capsys):
    """(exit status, stdout, stderr) of the command line, argparse exits included."""
    try:
        status = main(argv)
    except SystemExit as exit_:
        status = exit_.code
    captured = capsys.readouterr()
    return status, captured.out, captured.err


@pytest.fixture
def workspace(tmp_path):
    """A folder with a small OBJ mesh, a flat grid and bad .npy fields."""
    sphere = meshes.icosphere(1)
    sphere.to_trimesh().export(tmp_path / "mesh.obj")
    meshes.grid(4, 4).to_trimesh().export(tmp_path / "flat.obj")
    faces = sphere.n_faces
    np.save(tmp_path / "zero.npy", np.zeros((faces, 3)))
    np.save(tmp_path / "normal.npy", sphere.face_normals.numpy())
    np.save(tmp_path / "text.npy", np.full((faces, 3), "a"))
    np.save(tmp_path / "int.npy", np.ones((faces, 3), dtype=np.int64))
    np.save(tmp_path / "complex.npy", np.ones((faces, 3), dtype=np.complex128))
    np.save(tmp_path / "object.npy", np.array([None] * faces, dtype=object), allow_pickle=True)
    (tmp_path / "folder").mkdir()
    return tmp_path


CLI_CASES = [
    # (arguments, exit status, words in the one error line); MESH is the workspace's mesh.obj
    (["--t", "0"], 2, "--t: must not be 0"),
    (["--t", "nan"], 2, "--t: must be finite"),
    (["--t", "inf"], 2, "--t: must be finite"),
    (["--t", "soon"], 2, "--t: must be a number"),
    (["--n", "1"], 2, "--n: must be at least 2"),
    (["--n", "100000000000"], 2, "needs about"),
    (["--n", "5000000"], 2, "more than the limit of 4 GB"),
    (["--seed", "-1"], 2, "--seed: must be at least 0"),
    (["--k", "0"], 2, "--k: must be at least 1"),
    (["--max-memory", "-1"], 2, "--max-memory: must be a positive number of GB"),
    (["--field", "zero.npy"], 2, "zero field"),
    (["--field", "normal.npy"], 2, "normal to the surface"),
    (["--field", "text.npy"], 2, "text values"),
    (["--field", "int.npy"], 2, "integer values"),
    (["--field", "complex.npy"], 2, "complex values"),
    (["--field", "object.npy"], 2, "Python objects"),
    (["--field", "absent.npy"], 2, "field file not found"),
    (["--field", "v.txt"], 2, "--field must be one of"),
    (["--save", "mesh.obj"], 2, "is the input mesh"),
    (["--out", "mesh.obj"], 2, "must end in .png"),
    (["--save", "lines.xyz"], 2, "must end in .npz, .ply, .obj, .vtk"),
    (["--out", "folder"], 2, "is a folder"),
    (["--out", "/dev/null"], 2, "must end in .png"),
    (["--save", "missing/lines.npz"], 2, "folder missing does not exist"),
    (["--out", "same.png", "--save", "same.png"], 2, "must end in .npz"),
    (["--field", "zero.npy", "--save", "zero.npy"], 2, "must end in .npz"),
]


@pytest.mark.parametrize("arguments, status, words", CLI_CASES)
def test_flow_refuses_bad_options_in_one_line(workspace, capsys, monkeypatch, arguments, status, words):
    monkeypatch.chdir(workspace)
    before = snapshot(workspace)
    code, out, err = run_cli(["flow", "mesh.obj", "--out", "", *arguments, "--quiet"], capsys)
    assert code == status
    assert one_line(err) and err.startswith("torchflow flow: error:") and words in err, err
    assert snapshot(workspace) == before  # nothing written, nothing overwritten


@pytest.mark.parametrize(
    "arguments, words",
    [
        (["flow", "flat.obj", "--field", "grad-z"], "flat mesh"),
        (["flow", "folder"], "is a folder, not a mesh file"),
        (["flow", "absent.obj"], "mesh file not found"),
        (["info", "folder"], "is a folder, not a mesh file"),
        (["demo", "--subdivisions", "-1"], "--subdivisions: must be between 0 and 9"),
        (["demo", "--subdivisions", "40"], "--subdivisions: must be between 0 and 9"),
        (["demo", "--method", "euler"], "invalid choice"),
    ],
)
def test_commands_refuse_bad_meshes_and_sizes_in_one_line(workspace, capsys, monkeypatch, arguments, words):
    monkeypatch.chdir(workspace)
    before = snapshot(workspace)
    extra = ["--out", "", "--quiet"] if arguments[0] != "info" else []
    code, out, err = run_cli(arguments + extra, capsys)
    assert code == 2 and one_line(err) and words in err, err
    assert snapshot(workspace) == before


def test_no_finite_flowline_writes_nothing_and_exits_1(workspace, capsys, monkeypatch):
    module = importlib.import_module("torchflow.flow")  # the package's name is the function

    def all_escaped(mesh, v, points, times, factor=1.0):
        points.fill_(math.nan)  # what a blown-up flow returns
        return torch.ones(mesh.n_vertices, dtype=torch.bool)

    monkeypatch.chdir(workspace)
    monkeypatch.setattr(module, "escape_mask", all_escaped)
    before = snapshot(workspace)
    code, out, err = run_cli(["flow", "mesh.obj", "--out", "p.png", "--save", "l.npz", "--n", "3", "--quiet"], capsys)
    assert code == 1 and one_line(err) and "every flowline escaped" in err
    assert "escaped flowlines: 42 of 42" in out
    assert snapshot(workspace) == before


def test_a_failed_write_on_the_command_line_is_one_line_and_leaves_nothing(workspace, capsys, monkeypatch):
    monkeypatch.chdir(workspace)
    monkeypatch.setattr(np, "savez_compressed", _disk_full)
    before = snapshot(workspace)
    code, out, err = run_cli(["flow", "mesh.obj", "--out", "", "--save", "l.npz", "--n", "3", "--quiet"], capsys)
    assert code == 2 and one_line(err) and "--save l.npz: the write failed" in err and "No space left" in err
    assert snapshot(workspace) == before


def test_warnings_appear_in_the_summary_in_plain_words(capsys, tmp_path):
    """cow.obj has one pinch vertex: a note in the summary, no raw warning lines anywhere."""
    path = shared_mesh_path("cow.obj")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing may escape the command's own recording
        code, out, err = run_cli(["flow", str(path), "--out", "", "--n", "3", "--k", "5", "--quiet"], capsys)
    assert code == 0
    assert "note: the mesh has 1 non-manifold (pinch) vertex" in out
    assert "Warning" not in out + err and "beta" not in out + err
