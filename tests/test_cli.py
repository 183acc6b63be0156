"""The command line end to end on small meshes: exit codes, files written, error lines."""
import os

import numpy as np
import pytest

from helpers import shared_mesh_path
from torchflow.cli import main


def read_png(path):
    import matplotlib.image

    return matplotlib.image.imread(str(path))


def assert_not_blank(path):
    image = read_png(path)
    assert image.ndim == 3 and image.shape[0] >= 100
    background = image[0, 0]
    differing = np.abs(image[..., :3] - background[:3]).sum(-1) > 0.05
    assert differing.mean() > 0.05


def test_demo_writes_a_picture_and_a_summary(tmp_path, capsys):
    out = tmp_path / "demo.png"
    saved = tmp_path / "lines.npz"
    assert main(["demo", "--subdivisions", "2", "--k", "10", "--out", str(out), "--save", str(saved), "--quiet"]) == 0
    summary = capsys.readouterr().out
    assert "162 vertices, 320 faces" in summary
    assert "products with D_v" in summary and "escaped flowlines: 0" in summary
    assert_not_blank(out)
    assert np.load(saved)["points"].shape == (30, 162, 3)


def test_an_uncompressed_save_and_its_misuse(tmp_path, capsys):
    import zipfile

    saved = tmp_path / "lines.npz"
    common = ["demo", "--subdivisions", "1", "--out", "", "--quiet", "--field", "grad-z"]
    assert main(common + ["--save", str(saved), "--uncompressed"]) == 0
    with zipfile.ZipFile(saved) as archive:
        assert {entry.compress_type for entry in archive.infolist()} == {zipfile.ZIP_STORED}
    assert np.load(saved)["points"].shape == (30, 42, 3)
    capsys.readouterr()
    for misuse in ([], ["--save", str(tmp_path / "lines.ply")]):
        assert main(common + misuse + ["--uncompressed"]) == 2
        assert "--uncompressed applies to a .npz file" in capsys.readouterr().err
    assert not (tmp_path / "lines.ply").exists()


def test_flow_on_a_mesh_file(tmp_path, capsys):
    mesh = shared_mesh_path("bunny.obj")
    out = tmp_path / "bunny.png"
    lines = tmp_path / "lines.ply"
    assert main(["flow", str(mesh), "--field", "rot-z", "--t", "0.05", "--n", "5", "--out", str(out), "--save", str(lines), "--quiet"]) == 0
    summary = capsys.readouterr().out
    assert "bunny.obj: 3301 vertices" in summary and "5 samples" in summary
    assert_not_blank(out)
    assert lines.read_bytes().startswith(b"ply")


def test_flow_with_a_field_file(tmp_path, capsys):
    from torchflow import meshes

    mesh = meshes.icosphere(1)
    path = tmp_path / "sphere.obj"
    mesh.to_trimesh().export(path)
    field = np.random.default_rng(0).normal(size=(mesh.n_faces, 3))
    np.save(tmp_path / "v.npy", field)
    assert main(["flow", str(path), "--field", str(tmp_path / "v.npy"), "--n", "3", "--out", str(tmp_path / "p.png"), "--quiet"]) == 0
    np.save(tmp_path / "bad.npy", field[:-1])
    assert main(["flow", str(path), "--field", str(tmp_path / "bad.npy"), "--quiet"]) == 2
    assert f"a field must have shape (|F|, 3) = ({mesh.n_faces}, 3)" in capsys.readouterr().err


def test_info_reports_defects_in_plain_words(capsys):
    assert main(["info", str(shared_mesh_path("cow.obj"))]) == 0
    report = capsys.readouterr().out
    assert "2903 vertices, 5804 faces" in report and "1 pinch vertex" in report


def write_obj(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "command, content, message",
    [
        ("flow", None, "mesh file not found"),
        ("info", None, "mesh file not found"),
        ("flow", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "out of range"),
        ("flow", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "zero-area"),
        ("flow", "v 0 0 zero\n", "mesh.obj:1: could not convert string to float"),
        ("info", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "out of range"),
    ],
)
def test_errors_are_one_line_with_status_2(tmp_path, capsys, command, content, message):
    path = tmp_path / "mesh.obj"
    if content is not None:
        write_obj(path, content)
    assert main([command, str(path), "--quiet"] if command == "flow" else [command, str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"torchflow {command}: error:")
    assert message in err


def test_bad_options_exit_2_in_one_line(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["demo", "--method", "euler"])
    assert exit_info.value.code == 2
    assert "invalid choice: 'euler'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["demo", "--n", "0"])
    err = capsys.readouterr().err
    assert "must be at least 2" in err and len(err.strip().splitlines()) == 1


def test_every_command_has_help(capsys):
    for command in (["--help"], ["demo", "--help"], ["flow", "--help"], ["info", "--help"]):
        with pytest.raises(SystemExit) as exit_info:
            main(command)
        assert exit_info.value.code == 0
    assert "MESH" in capsys.readouterr().out


def test_cache_dir_keeps_the_eigenpairs_and_the_picture_says_how_many_lines(tmp_path, capsys):
    cache = tmp_path / "cache"
    arguments = ["demo", "--subdivisions", "5", "--k", "10", "--n", "3", "--cache-dir", str(cache), "--quiet"]
    assert main(arguments + ["--out", str(tmp_path / "a.png")]) == 0
    first = capsys.readouterr().out
    assert f"eigenpairs cached in {cache}" in first
    assert "4000 of 10242 flowlines, a random subset" in first
    assert [p.name.endswith("-11.npz") for p in cache.iterdir()] == [True]
    assert main(arguments + ["--out", ""]) == 0
    assert "eigenpairs cached" in capsys.readouterr().out


def test_a_cache_dir_that_cannot_be_written_is_a_note_and_the_run_goes_on(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    status = main(["demo", "--subdivisions", "1", "--k", "5", "--cache-dir", str(blocker), "--out", "", "--quiet"])
    captured = capsys.readouterr()
    assert status == 0 and captured.err == ""
    assert f"note: the eigenpair cache {blocker} cannot be written (it is a file, not a folder)" in captured.out
    assert "eigenpairs cached in" not in captured.out and blocker.read_text() == "x"


def test_the_memory_limit_shrinks_the_basis_instead_of_refusing(tmp_path, capsys):
    # 30 samples of 10242 vertices are 7.4 MB; 0.02 GB leaves the basis about 12 MB (about 50 blocks).
    assert main(["demo", "--subdivisions", "5", "--field", "rot-z", "--t", "1", "--n", "30", "--max-memory", "0.02",
                 "--out", "", "--quiet"]) == 0
    summary = capsys.readouterr().out
    assert "escaped flowlines: 0" in summary and "Krylov basis of at most" in summary


@pytest.mark.parametrize("given, expected", [(None, "1"), ("0", "0")])
def test_the_program_turns_on_huge_page_allocation_unless_the_environment_says(monkeypatch, given, expected):
    import torchflow.cli as cli
    import torchflow.process_memory as process_memory

    # Set first, so that monkeypatch restores the variable's absence too: entry() sets it.
    monkeypatch.setenv("THP_MEM_ALLOC_ENABLE", "0")
    if given is None:
        monkeypatch.delenv("THP_MEM_ALLOC_ENABLE")
    else:
        monkeypatch.setenv("THP_MEM_ALLOC_ENABLE", given)
    calls = []
    # The program's own process keeps freed memory; this test's process must not.
    monkeypatch.setattr(process_memory, "keep_freed_memory", lambda: calls.append(True))
    monkeypatch.setattr(cli, "main", lambda: 0)
    with pytest.raises(SystemExit):
        cli.entry()
    assert os.environ["THP_MEM_ALLOC_ENABLE"] == expected
    assert calls == [True]


def test_importing_torchflow_allocates_nothing_before_the_program_can_set_the_allocator():
    """torch reads THP_MEM_ALLOC_ENABLE at its first CPU allocation: none may happen at import."""
    import subprocess
    import sys

    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as mode:
            offered = "[never]" not in mode.read()
    except OSError:
        offered = False
    if not offered:
        pytest.skip("no transparent huge pages on this system")
    script = (
        "import os, resource\n"
        "import torchflow, torchflow.cli\n"
        "os.environ['THP_MEM_ALLOC_ENABLE'] = '1'\n"
        "import torch\n"
        "before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
        "torch.empty(64 << 17, dtype=torch.float64).fill_(1)\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n"
    )
    faults = int(subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout)
    # 64 MiB on 4 KiB pages is 16384 faults; on huge pages a few hundred.
    assert faults < 4096, faults


def test_info_and_flow_say_when_renumbering_pays(tmp_path, capsys, monkeypatch):
    from torchflow import meshes, ordering

    mesh = meshes.icosphere(4)
    faces = "\n".join(f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces.tolist())
    vertices = "\n".join(f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.vertices.tolist())
    path = write_obj(tmp_path / "sphere.obj", vertices + "\n" + faces + "\n")
    assert main(["info", str(path)]) == 0
    assert "vertex order: neighbours" in capsys.readouterr().out
    monkeypatch.setattr(ordering, "LARGE_MESH", 1000)
    monkeypatch.setattr(ordering, "SCATTERED_GAP", 100)  # the thresholds of a 2.6M mesh, scaled down
    assert main(["info", str(path)]) == 0
    assert "scattered: at this size torchflow.spatially_ordered" in capsys.readouterr().out
    assert main(["flow", str(path), "--field", "grad-z", "--n", "3", "--out", "", "--quiet"]) == 0
    assert "note: vertex order" in capsys.readouterr().out
