"""Flowlines on a mesh whose density varies strongly (Fig. 6.11: "more aesthetic where denser").

The mesh is an icosphere whose vertices are moved along the sphere by a conformal map
(stereographic projection from the south pole, the plane scaled by 1 / ``--squeeze``, projected
back): triangles keep their shapes (angles change only by the map's variation across a face),
but their size falls from the south pole to the north pole, edge lengths by squeeze² and the
vertex density by squeeze⁴. The visualization of Fig. 6.10 is drawn on it: a v_LB field
(k = 100, seed 0, normalized), a flowline from every vertex with t = 0.1 r_M, |v| as face colour,
seen from the north (dense), the side and the south (sparse). A few thousand vertices, as the
thesis's meshes: at 10242 (icosphere(5)) the north cap's lines cover it black.

The table compares the north cap (z > 0.5) with the south cap (z < −0.5): vertices per unit
area (= flowlines per unit area: one per vertex), mean edge / r_M, and what makes a line look
right: its max sample distance to the traced path of the same field (``torchflow.Tracer``, the
error of ``tracing_comparison.py``) and to the surface, both / r_M.

    python benchmarks/experiments/irregular_mesh.py            # icosphere(4), squeeze 2.5
    python benchmarks/experiments/irregular_mesh.py --quick    # icosphere(3), k = 10, small, matplotlib
"""
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh.proximity
from matplotlib.image import imsave

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, markdown_table, parser, quiet_flowlines, write_report  # noqa: E402
from tracing_comparison import path_errors  # noqa: E402
from torchflow import Tracer, TriMesh, fields, meshes  # noqa: E402
from torchflow.viz import render  # noqa: E402

SAMPLES = 30
CAP = 0.5


def squeezed_sphere(subdivisions, squeeze):
    """An icosphere with its vertices moved towards the north pole by a conformal map of the sphere.

    Stereographic projection from the south pole (0, 0, −1), the plane scaled by 1 / ``squeeze``,
    then back: the sphere's area element is scaled by about squeeze⁻² at the north pole and
    squeeze² at the south pole. The south pole itself stays where it is.
    """
    sphere = meshes.icosphere(subdivisions)
    x, y, z = sphere.vertices.unbind(1)
    pole = 1 + z < 1e-12
    scale = 1.0 / (squeeze * torch.where(pole, 1.0, 1 + z))
    u, w = x * scale, y * scale
    r2 = u * u + w * w
    moved = torch.stack([2 * u, 2 * w, 1 - r2], 1) / (1 + r2).unsqueeze(1)
    return TriMesh(torch.where(pole.unsqueeze(1), sphere.vertices, moved), sphere.faces)


def main(argv=None):
    """Draw the picture; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--subdivisions", type=int, default=None, help="icosphere level (default 4, quick 3)")
    args_parser.add_argument("--squeeze", type=float, default=2.5, help="edge lengths vary by its square")
    args_parser.add_argument("--k", type=int, default=None, help="eigenfunctions in v_LB")
    args = args_parser.parse_args(argv)
    subdivisions = args.subdivisions if args.subdivisions is not None else (3 if args.quick else 4)
    k = args.k or (10 if args.quick else 100)
    size = (360, 360) if args.quick else (800, 800)
    backend = "matplotlib" if args.quick else "auto"
    args.out.mkdir(parents=True, exist_ok=True)

    mesh = squeezed_sphere(subdivisions, args.squeeze)
    r_M = mesh.characteristic_length
    t = 0.1 * r_M
    v = fields.random_lb_field(mesh, k=k, seed=0)
    flow = quiet_flowlines(mesh, v, t, SAMPLES)
    ours = flow.points.transpose(0, 1)  # (|V|, n, 3)
    traced = Tracer(mesh)(v, torch.arange(mesh.n_vertices), max_time=t)
    errors = path_errors(ours, traced, r_M)
    _, distance, _ = trimesh.proximity.closest_point(mesh.to_trimesh(), ours.reshape(-1, 3).numpy())
    off_surface = torch.from_numpy(distance).view(mesh.n_vertices, SAMPLES).amax(1) / r_M
    speed = v.norm(dim=1)
    image = render(mesh, flow, speed, camera=["top", "side", "bottom"], size=size, backend=backend,
                   max_lines=mesh.n_vertices, colorbar_title="|v|",
                   title=f"squeezed icosphere({subdivisions}), {mesh.n_vertices} V: from the north (dense), the side, the south (sparse)")
    png = args.out / "irregular_mesh.png"
    imsave(png, np.asarray(image))

    z = mesh.vertices[:, 2]
    face_z = mesh.face_centroids[:, 2]
    rows = []
    for label, vertices, faces in (("north cap (z > 0.5)", z > CAP, face_z > CAP),
                                   ("south cap (z < −0.5)", z < -CAP, face_z < -CAP)):
        area = mesh.face_areas[faces].sum()
        corners = mesh.vertices[mesh.faces[faces]]
        edge = (corners - corners.roll(1, dims=1)).norm(dim=2).mean()
        rows.append([label, int(vertices.sum()), f"{vertices.sum() / area:.0f}", f"{edge / r_M:.4f}",
                     f"{errors[vertices].median():.2e}", f"{errors[vertices].quantile(0.9):.2e}",
                     f"{errors[vertices].max():.2e}", f"{off_surface[vertices].median():.2e}",
                     f"{off_surface[vertices].max():.2e}", f"{speed[faces].mean():.2f}"])
    write_report(args.out, "irregular_mesh", command_line("irregular_mesh.py", argv), [
        f"icosphere({subdivisions}) squeezed towards the north pole by {args.squeeze:g} (edge lengths ~{args.squeeze ** 2:g}× "
        f"shorter there than at the south pole); v_LB (k = {k}, seed 0), t = 0.1 r_M (r_M = {r_M:.4f}), n = {SAMPLES}, "
        "a flowline from every vertex. Error = max distance between the 29 resampled points of ours and the traced "
        "path / r_M; off surface = max sample distance to the mesh / r_M. Vertices per area in the mesh's units "
        f"(the unit sphere). Picture: {png.name} (from the north, the side with north up, the south).",
        "",
        *markdown_table(["region", "vertices", "vertices (= lines) per area", "mean edge / r_M", "median error",
                         "90th pct", "max", "median off surface", "max off surface", "mean |v|"], rows),
    ])
    return rows


if __name__ == "__main__":
    main()
