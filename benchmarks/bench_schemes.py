"""The three schemes on every shared mesh: how far the flowlines go, which scheme auto ran, what it cost.

Field: the rotation about the z axis through the mesh's centroid, projected onto the faces
and normalized (eq. 5.3); t = 0.4 r_M, 13 samples, float64, tol 1e-8. Per mesh and scheme:
the farthest sample from the centroid in bounding-box diagonals, the flowlines with a sample
outside the bounding box widened by 10 % of its diagonal (or not finite), the products with
the derivation, and the median time of ``flowlines`` over ``--repeats`` calls; for ``auto``
the scheme it ran. The certificate's own cost is auto's time over the thesis's on the meshes
where auto kept the thesis's flow.

    python benchmarks/bench_schemes.py [--repeats 3] [--meshes cow.obj bunny.obj]
"""
import argparse
import sys
import warnings
from datetime import date
from pathlib import Path

import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
import torchflow as tf  # noqa: E402

from bench_learning import rotation_field  # noqa: E402
from torchflow.schemes import SCHEMES  # noqa: E402
from experiments.common import SHARED_MESHES, load_shared, median_time  # noqa: E402



def measure(mesh, repeats):
    v = rotation_field(mesh)
    t = 0.4 * mesh.characteristic_length
    low, high = mesh.vertices.min(0).values, mesh.vertices.max(0).values
    pad = 0.1 * mesh.bbox_diagonal
    centre = mesh.vertices.mean(0)
    row = {}
    for scheme in SCHEMES:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            seconds, lines = median_time(lambda: tf.flowlines(mesh, v, t, 13, scheme=scheme), repeats)
        points = lines.points
        outside = ~((points >= low - pad) & (points <= high + pad)).all(2).all(0)
        farthest = float(torch.linalg.vector_norm(points - centre, dim=2).max()) / mesh.bbox_diagonal
        row[scheme] = dict(farthest=farthest, outside=int(outside.sum()), matvecs=lines.info.matvecs,
                           seconds=seconds, ran=lines.scheme.scheme)
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--meshes", nargs="+", default=None)
    args = parser.parse_args(argv)
    if not SHARED_MESHES.is_dir():
        raise SystemExit(f"{SHARED_MESHES} not found: the benchmark needs the shared meshes")
    names = args.meshes or sorted(p.name for p in SHARED_MESHES.iterdir() if p.suffix in (".obj", ".off"))
    lines = [
        f"{date.today()}, torch {torch.__version__}, {torch.get_num_threads()} threads, float64, median of "
        f"{args.repeats}; command: `python benchmarks/bench_schemes.py --repeats {args.repeats}`",
        "",
        "| mesh | |V| | thesis: farthest (diag.) | outside | stable: farthest | outside | auto ran | auto: outside "
        "| products thesis / stable | time thesis / stable / auto (s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    kept = []
    rows = {}
    for name in names:
        mesh = load_shared(name)
        r = rows[name] = measure(mesh, args.repeats)
        th, st, au = r["thesis"], r["stable"], r["auto"]
        lines.append(
            f"| {name} | {mesh.n_vertices} | {th['farthest']:.3g} | {th['outside']} | {st['farthest']:.3g} | {st['outside']} "
            f"| {au['ran']} | {au['outside']} | {th['matvecs']} / {st['matvecs']} "
            f"| {th['seconds']:.3f} / {st['seconds']:.3f} / {au['seconds']:.3f} |"
        )
        if au["ran"] == "thesis":
            kept.append(au["seconds"] / th["seconds"])
        print(f"{name} done", file=sys.stderr)
    if kept:
        lines += ["", f"auto's time over the thesis's where it kept the thesis's flow (the certificate's cost): "
                      + ", ".join(f"{k:.2f}" for k in kept)]
    print("\n".join(lines))
    return rows


if __name__ == "__main__":
    main()
