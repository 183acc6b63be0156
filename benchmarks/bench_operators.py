"""Time to build D_v = I_FV [v]•ᵀ grad on icospheres, torch vs scipy.sparse.

For each size: the first build (pattern + index maps + geometry + values), a rebuild
for a new field with the cached pattern, the same construction with scipy.sparse
(COO triplets summed into CSR, the usual way), and the peak memory of the torch build
(maximum resident set size of a fresh process, minus the same process before the
build). Medians of repeats; each size runs in its own subprocess.

    python benchmarks/bench_operators.py                      # 2562 … 2621442
    python benchmarks/bench_operators.py --levels 4 5 --repeats 3
"""
import argparse
import json
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from torchflow import CovariantDerivative, meshes  # noqa: E402


def timed(function, repeats):
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def scipy_covariant_derivative(vertices, faces, v):
    """D_v from per-face hat gradients, assembled with scipy.sparse.coo_matrix → csr."""
    corners = vertices[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    double_area = np.linalg.norm(cross, axis=1)
    normals = cross / double_area[:, None]
    opposite = corners[:, [2, 0, 1]] - corners[:, [1, 2, 0]]
    gradients = np.cross(normals[:, None, :], opposite) / double_area[:, None, None]
    directional = np.einsum("fbc,fc->fb", gradients, v)
    vertex_area = np.bincount(faces.ravel(), np.repeat(double_area / 6, 3), minlength=len(vertices))
    weights = (double_area / 6)[:, None] / vertex_area[faces]
    values = weights[:, :, None] * directional[:, None, :]
    rows = np.repeat(faces[:, :, None], 3, axis=2)
    cols = np.repeat(faces[:, None, :], 3, axis=1)
    n = len(vertices)
    return scipy.sparse.coo_matrix((values.ravel(), (rows.ravel(), cols.ravel())), shape=(n, n)).tocsr()


def measure(level, repeats, dtype):
    """Runs in a subprocess: one icosphere level, returns a dict of figures."""
    mesh = meshes.icosphere(level, dtype=dtype)
    generator = torch.Generator().manual_seed(0)

    def random_field():
        w = torch.randn(mesh.n_faces, 3, generator=generator, dtype=dtype)
        return w - (w * mesh.face_normals).sum(1, keepdim=True) * mesh.face_normals

    v = random_field()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    build = CovariantDerivative(mesh)
    D = build(v)
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    first = timed(lambda: CovariantDerivative(mesh)(v), repeats)
    fields = [random_field() for _ in range(repeats)]
    rebuild = timed(lambda: build(fields.pop()), repeats)
    rebuild_unchecked = timed(lambda: build(v, check=False), repeats)
    X, F, v_np = mesh.vertices.numpy(), mesh.faces.numpy(), v.numpy()
    reference = scipy_covariant_derivative(X, F, v_np)
    scipy_time = timed(lambda: scipy_covariant_derivative(X, F, v_np), repeats)
    difference = abs(reference - scipy.sparse.csr_matrix(
        (D.values().numpy(), D.col_indices().numpy(), D.crow_indices().numpy()), shape=reference.shape
    )).max()
    return {
        "level": level,
        "n_vertices": mesh.n_vertices,
        "nnz": build.nnz,
        "first": first,
        "rebuild": rebuild,
        "rebuild_unchecked": rebuild_unchecked,
        "scipy": scipy_time,
        "peak_mb": (rss_after - rss_before) / 1024.0,
        "max_abs_difference": float(difference) / float(abs(reference).max()),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--levels", type=int, nargs="+", default=[4, 5, 6, 7, 8, 9], help="icosphere subdivisions (4 → 2562, 7 → 163842, 9 → 2621442)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", choices=["float64", "float32"], default="float64")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    dtype = getattr(torch, args.dtype)
    if args.one is not None:
        print(json.dumps(measure(args.one, args.repeats, dtype)))
        return None
    rows = []
    for level in args.levels:
        repeats = args.repeats if level <= 7 else max(1, args.repeats // 2)
        output = subprocess.run(
            [sys.executable, __file__, "--one", str(level), "--repeats", str(repeats), "--dtype", args.dtype],
            check=True, capture_output=True, text=True,
        ).stdout
        rows.append(json.loads(output.strip().splitlines()[-1]))
        print(f"level {level} done: {rows[-1]['n_vertices']} vertices", file=sys.stderr)
    lines = [
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}, {args.dtype}, median of {args.repeats} repeats",
        "",
        "| |V| | nnz | first build (ms) | rebuild, new v (ms) | rebuild, check=False (ms) | scipy.sparse build (ms) | scipy / rebuild | peak memory of first build (MB) | rel. diff. vs scipy |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['n_vertices']} | {r['nnz']} | {1e3 * r['first']:.1f} | {1e3 * r['rebuild']:.1f} | {1e3 * r['rebuild_unchecked']:.1f} | "
            f"{1e3 * r['scipy']:.1f} | {r['scipy'] / r['rebuild']:.1f}× | {r['peak_mb']:.0f} | {r['max_abs_difference']:.1e} |"
        )
    table = "\n".join(lines)
    print(table)
    return table


if __name__ == "__main__":
    main()
