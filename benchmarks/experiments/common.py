"""Shared pieces of the chapter-6 experiments: command line, meshes, refinement, tables.

Every experiment script puts this folder and the repository root on ``sys.path`` so that it
runs both as ``python benchmarks/experiments/<name>.py`` and when imported by path (the smoke
tests).
"""
import argparse
import statistics
import sys
import time
import warnings
from datetime import date
from pathlib import Path

import numpy as np
import torch
import trimesh.remesh

from torchflow import FlowlineEscapeWarning, MeshWarning, TriMesh, flowlines
from torchflow.metrics import error_curve

REPO = Path(__file__).resolve().parents[2]
SHARED_MESHES = REPO.parent / "shared" / "meshes"
DEFAULT_OUT = REPO / "benchmarks" / "out" / "experiments"
#: Error thresholds (units of r_M) of the E(e_th) curves and the probes printed in the tables.
THRESHOLDS = np.logspace(-6, 0, 121)
PROBES = (1e-4, 1e-3, 1e-2)


def parser(description):
    """An argument parser with the options every experiment has: ``--quick`` and ``--out``."""
    result = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    result.add_argument("--quick", action="store_true", help="a small version that runs in seconds")
    result.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT})")
    return result


def load_shared(name):
    """A mesh of ../shared/meshes as a float64 TriMesh, without the fold-over warnings.

    Raises
    ------
    FileNotFoundError
        When the shared meshes are not next to this checkout.
    """
    path = SHARED_MESHES / name
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: the shared test meshes are not next to this checkout")
    with warnings.catch_warnings():
        # frog and camelhead have fold-overs; the experiments use them as they are, like the thesis.
        warnings.simplefilter("ignore", MeshWarning)
        return TriMesh.load(path)


def subdivide(mesh, levels):
    """Midpoint subdivisions of ``mesh``: [(mesh_0 = mesh, parents_0), (mesh_1, parents_1), ...].

    Each level splits every triangle into four in its own plane, so the surface is unchanged and
    a piecewise-constant face field carries over exactly: face f of level l lies inside face
    ``parents_l[f]`` of level 0. The original vertices keep their ids at every level.
    """
    vertices, faces = mesh.vertices.numpy(), mesh.faces.numpy()
    parents = np.arange(len(faces))
    result = [(mesh, torch.from_numpy(parents))]
    for _ in range(levels):
        vertices, faces, children = trimesh.remesh.subdivide(vertices, faces, return_index=True)
        level_parents = np.empty(len(faces), dtype=np.int64)
        for parent, child in children.items():
            level_parents[child] = parent
        parents = parents[level_parents]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MeshWarning)
            result.append((TriMesh(vertices, faces, dtype=mesh.dtype), torch.from_numpy(parents)))
    return result


def quiet_flowlines(*args, **kwargs):
    """``torchflow.flowlines`` without escape warnings: the experiments count escapes in their tables
    (``Flowlines.escaped``) instead."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlowlineEscapeWarning)
        return flowlines(*args, **kwargs)


def resample_by_arc_length(points, n, length):
    """Points at equal arc length along polylines, each cut to its own length.

    Parameters
    ----------
    points : (S, m, 3) tensor
        S polylines of m vertices.
    n : int
        Samples per polyline, from the first vertex (arc length 0) to ``length``.
    length : (S,) tensor
        Arc length to stop at, at most the polyline's length.

    Returns
    -------
    (S, n, 3) tensor
    """
    steps = torch.linalg.vector_norm(points[:, 1:] - points[:, :-1], dim=2)
    arc = torch.cat([steps.new_zeros(len(points), 1), steps.cumsum(1)], 1)
    query = length.unsqueeze(1) * torch.linspace(0.0, 1.0, n, dtype=points.dtype)
    upper = torch.searchsorted(arc.contiguous(), query.contiguous(), right=True).clamp(1, points.shape[1] - 1)
    lower = upper - 1
    start, stop = arc.gather(1, lower), arc.gather(1, upper)
    span = stop - start
    # Repeated points (a line that stopped) have zero span: stay on the first of them.
    weight = torch.where(span > 0, (query - start) / torch.where(span > 0, span, 1.0), 0.0).clamp(0, 1)
    first = points.gather(1, lower.unsqueeze(2).expand(-1, -1, 3))
    second = points.gather(1, upper.unsqueeze(2).expand(-1, -1, 3))
    return first + weight.unsqueeze(2) * (second - first)


def polyline_lengths(points):
    """(S,) lengths of polylines (S, m, 3)."""
    return torch.linalg.vector_norm(points[:, 1:] - points[:, :-1], dim=2).sum(1)


def curve(statistic):
    """(THRESHOLDS, E(e_th)) of a per-flowline statistic, for ``plot_error_curves``."""
    return THRESHOLDS, error_curve(torch.as_tensor(statistic), THRESHOLDS).numpy()


def below(statistic, threshold):
    """Percentage of entries of ``statistic`` below ``threshold``."""
    return float(100.0 * (torch.as_tensor(statistic) < threshold).double().mean())


def median_time(function, repeats):
    """(median wall time in seconds over ``repeats`` calls, the last result)."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def markdown_table(header, rows):
    """Lines of a markdown table: ``header`` is a list of column names, ``rows`` lists of cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines


def write_report(out, name, command, lines):
    """Write ``out/<name>.md`` (a provenance line, then ``lines``), print it and return its path."""
    provenance = (
        f"{date.today()}, torch {torch.__version__}, {torch.get_num_threads()} threads, float64; "
        f"command: `{command}`"
    )
    text = "\n".join([provenance, ""] + list(lines)) + "\n"
    path = Path(out) / f"{name}.md"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(text)
    return path


def command_line(script, argv):
    """The command that reproduces a run, for the report."""
    arguments = sys.argv[1:] if argv is None else argv
    return " ".join(["python", f"benchmarks/experiments/{script}"] + [str(a) for a in arguments])
