"""Functional flowlines beside the face-walking tracer's paths on the teddy, as a picture (Fig. 6.3).

The same v_LB field as ``tracing_comparison.py`` (k = 100, seed 0), flowlines of t = 0.2 r_M
from random vertices: ours (``torchflow.flowlines``, 60 samples) on the left, the tracer's
exact paths of the same field for the same time (``torchflow.Tracer``, resampled to 60 points
at equal arc length) on the right, in the same view. The bottom row is a close-up of the
mesh within ``--zoom`` r_M of one vertex (in space), with the lines from every vertex within
half that distance. The table
gives, for the lines drawn, the max sample distance between ours and the traced path (the
error of ``tracing_comparison.py``, / r_M) and how far our samples are from the surface (the
traced paths lie on it by construction).

    python benchmarks/experiments/tracing_picture.py            # 1500 seeds, close-up at vertex 6972
    python benchmarks/experiments/tracing_picture.py --quick    # 100 seeds, k = 10, small, matplotlib
"""
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh.proximity
from matplotlib.image import imsave

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, load_shared, markdown_table, parser, quiet_flowlines, write_report  # noqa: E402
from locality_pictures import neighbourhood  # noqa: E402
from tracing_comparison import FLOW_SAMPLES, path_errors  # noqa: E402
from torchflow import Tracer, fields  # noqa: E402
from torchflow.viz import render  # noqa: E402


def main(argv=None):
    """Draw the picture; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--seeds", type=int, default=None, help="random seed vertices drawn on the whole mesh")
    args_parser.add_argument("--k", type=int, default=None, help="eigenfunctions in v_LB")
    args_parser.add_argument("--centre", type=int, default=6972, help="vertex at the middle of the close-up")
    args_parser.add_argument("--zoom", type=float, default=0.35, help="radius of the close-up (r_M); lines from half of it")
    args = args_parser.parse_args(argv)
    n_seeds = args.seeds or (100 if args.quick else 1500)
    k = args.k or (10 if args.quick else 100)
    size = (360, 300) if args.quick else (900, 750)
    backend = "matplotlib" if args.quick else "auto"
    args.out.mkdir(parents=True, exist_ok=True)

    mesh = load_shared("teddy.off")
    r_M = mesh.characteristic_length
    t = 0.2 * r_M
    v = fields.random_lb_field(mesh, k=k, seed=0)
    flow = quiet_flowlines(mesh, v, t, FLOW_SAMPLES)
    tracer = Tracer(mesh)
    local, kept = neighbourhood(mesh, args.centre, args.zoom * r_M)
    rng = np.random.default_rng(0)
    groups = {
        "whole mesh": torch.from_numpy(np.sort(rng.choice(mesh.n_vertices, n_seeds, replace=False))),
        # Lines from the inner half of the close-up, so that they stay on the drawn piece.
        f"within {args.zoom / 2:g} r_M of vertex {args.centre}": torch.nonzero(
            (mesh.vertices - mesh.vertices[args.centre]).norm(dim=1) < args.zoom / 2 * r_M).squeeze(1),
    }
    surface = mesh.to_trimesh()
    rows, image_rows = [], []
    for (label, seeds), shown in zip(groups.items(), (mesh, local)):
        ours = flow.points[:, seeds]
        traced = tracer(v, seeds, max_time=t)
        theirs = traced.resample(FLOW_SAMPLES).transpose(0, 1)
        errors = path_errors(ours.transpose(0, 1), traced, r_M)
        _, off_surface, _ = trimesh.proximity.closest_point(surface, ours.reshape(-1, 3).numpy())
        off_surface = torch.from_numpy(off_surface).view(FLOW_SAMPLES, -1).amax(0) / r_M
        camera = None if shown is mesh else mesh.face_normals[(mesh.faces == args.centre).any(1)].mean(0).numpy()
        images = [
            np.asarray(render(shown, lines, camera=camera, size=size, title=f"{name}, {label}", backend=backend,
                              max_lines=len(seeds), up_axis="y"))
            for name, lines in (("functional flowlines", ours), ("traced paths", theirs))
        ]
        image_rows.append(np.concatenate(images, 1))
        rows.append([label, len(seeds), f"{errors.median():.2e}", f"{errors.quantile(0.9):.2e}", f"{errors.max():.2e}",
                     f"{off_surface.median():.2e}", f"{off_surface.max():.2e}",
                     int((~traced.stopped_by("time")).sum())])
    png = args.out / "tracing_picture.png"
    imsave(png, np.concatenate(image_rows, 0))
    write_report(args.out, "tracing_picture", command_line("tracing_picture.py", argv), [
        f"Teddy ({mesh.n_vertices} V), v_LB (k = {k}, seed 0), t = 0.2 r_M, {FLOW_SAMPLES} samples; left ours, right "
        f"the tracer's paths (resampled to {FLOW_SAMPLES} points), same view. Error = max distance between the 29 "
        "resampled points of tracing_comparison.py / r_M; off surface = max distance of our samples to the mesh / r_M. "
        f"Picture: {png.name} (top: the whole mesh, bottom: the close-up).",
        "",
        *markdown_table(["lines from", "lines", "median error", "90th pct", "max", "median off surface",
                         "max off surface", "traced paths stopped early"], rows),
    ])
    return rows


if __name__ == "__main__":
    main()
