"""Locality at single vertices, as pictures (Fig. 6.8): the ball F_in by two geodesics, side by side.

For each centre p, F_in = {faces with a vertex at geodesic distance < d = 0.4 r_M} is drawn
(red) on the part of the mesh within 1 r_M of p, with ``--flowlines`` flowlines from p, each
of v_in ∪ v_out for its own random v_out (t = 0.2 r_M, n = 30, as the thesis's Fig. 6.8);
left the plain heat method's ball (the thesis's [CWW13]), right the exact one. v_in and the
v_out are the same on both sides (one seed), so the two pictures differ only by the ball.
The table gives per side |F_in|, the faces of F_in further than 0.6 r_M from p in space (a
heat-method ball that leaks), the spread of the flowlines (largest distance between
corresponding samples of any two / r_M: the locality error of Fig. 6.7 for k lines) and their
extent (furthest geodesic distance from p, exact, / r_M), and the spread when the same
fields agree out to 0.6 r_M instead of d (how much of it comes from beyond d).

    python benchmarks/experiments/locality_pictures.py                 # the CENTRES below
    python benchmarks/experiments/locality_pictures.py --centres teddy:4686 --flowlines 20
    python benchmarks/experiments/locality_pictures.py --quick         # bunny 0, 3 flowlines, small, matplotlib
"""
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from matplotlib.image import imsave

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, markdown_table, parser, quiet_flowlines, write_report  # noqa: E402
from locality import RADIUS, REACH, extents, load, random_lb_fields  # noqa: E402
from torchflow import CovariantDerivative, MeshWarning, TriMesh, fields  # noqa: E402
from torchflow.fields.spectral import eigenfunction_gradients  # noqa: E402
from torchflow.geodesic import geodesic_distance  # noqa: E402
from torchflow.viz import render  # noqa: E402

#: Default centres: the frog vertex where the plain heat method's distance goes negative
#: (geodesic_comparison.py) and the worst centres of locality.py on cat, teddy and bunny (the
#: bunny's also on its subdivision, where the original vertices keep their ids).
CENTRES = ("frog:581", "cat:3903", "teddy:6972", "bunny:2007", "bunny-sub1:2007")
METHODS = ("heat", "exact")
SAMPLES = 30
#: The picture shows the mesh within this distance of p in space (r_M).
VIEW = 1.0


def centre_flowlines(mesh, centre, ball, gradients, seed, count, operator, inner=None):
    """(n, count, 3) flowlines from ``centre`` of v_in ∪ v_out_j, the fields drawn from ``seed``.

    v_in is normalized on ``ball`` and used on ``inner`` (default ``ball``; a larger set makes
    the fields agree further out without changing v_in), v_out_j on the other faces.
    """
    generator = np.random.default_rng(seed)
    inner = ball if inner is None else inner
    outside = ~inner
    v_in = fields.normalize(mesh, random_lb_fields(mesh, gradients, generator, 1)[0], faces=ball)[0]
    lines = []
    for v_out in random_lb_fields(mesh, gradients, generator, count):
        v = v_in * inner.unsqueeze(1) + fields.normalize(mesh, v_out, faces=outside)[0] * outside.unsqueeze(1)
        flow = quiet_flowlines(mesh, v, 0.2 * mesh.characteristic_length, SAMPLES, operator=operator)
        lines.append(flow.points[:, centre])
    return torch.stack(lines, 1)


def neighbourhood(mesh, centre, radius):
    """The faces with all corners within ``radius`` of ``centre`` in space, as a TriMesh, and their ids."""
    near = (mesh.vertices - mesh.vertices[centre]).norm(dim=1) < radius
    kept = torch.nonzero(near[mesh.faces].all(1)).squeeze(1)
    members, faces = torch.unique(mesh.faces[kept], return_inverse=True)
    with warnings.catch_warnings():
        # The piece has the whole mesh's fold-overs (frog), already known.
        warnings.simplefilter("ignore", MeshWarning)
        return TriMesh(mesh.vertices[members], faces, dtype=mesh.dtype), kept


def main(argv=None):
    """Draw the pictures; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--centres", nargs="+", default=None, help="mesh:vertex pairs (meshes of locality.py)")
    args_parser.add_argument("--flowlines", type=int, default=None, help="flowlines (v_out fields) per centre")
    args_parser.add_argument("--k", type=int, default=None, help="eigenfunctions in v_LB")
    args_parser.add_argument("--seed", type=int, default=0)
    args = args_parser.parse_args(argv)
    centres = args.centres or (["bunny:0"] if args.quick else list(CENTRES))
    count = args.flowlines or (3 if args.quick else 10)
    k = args.k or (20 if args.quick else 100)
    size = (320, 320) if args.quick else (700, 700)
    # The quick run skips pyvista's start-up (a probe in a child process, seconds).
    backend = "matplotlib" if args.quick else "auto"
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in centres:
        name, _, vertex = spec.partition(":")
        mesh, centre = load(name), int(vertex)
        r_M = mesh.characteristic_length
        gradients = eigenfunction_gradients(mesh, k)
        operator = CovariantDerivative(mesh)
        exact = geodesic_distance(mesh, centre, method="exact", max_distance=REACH * r_M)
        local, kept = neighbourhood(mesh, centre, VIEW * r_M)
        far = (mesh.vertices[mesh.faces] - mesh.vertices[centre]).norm(dim=2).min(1).values > REACH * r_M
        camera = mesh.face_normals[(mesh.faces == centre).any(1)].mean(0)
        images = []
        for method in METHODS:
            distance = exact if method == "exact" else geodesic_distance(mesh, centre, method=method)
            ball = (distance[mesh.faces] < RADIUS * r_M).any(1)
            lines = centre_flowlines(mesh, centre, ball, gradients, args.seed, count, operator)
            spread = (lines.unsqueeze(1) - lines.unsqueeze(2)).norm(dim=3).amax() / r_M
            # The same fields, agreeing out to REACH: how much of the spread comes from beyond d.
            wide = centre_flowlines(mesh, centre, ball, gradients, args.seed, count, operator,
                                    inner=(distance[mesh.faces] < REACH * r_M).any(1))
            wide_spread = (wide.unsqueeze(1) - wide.unsqueeze(2)).norm(dim=3).amax() / r_M
            reach = extents(mesh, mesh.to_trimesh(), lines.permute(1, 0, 2).unsqueeze(2), exact.unsqueeze(0))[0] / r_M
            image = render(
                local, lines, ball[kept].double(), camera=camera.numpy(), size=size, cmap="coolwarm", clim=(0, 1),
                title=f"{name} {centre}, F_in by {method}: spread {spread:.1e} r_M", colorbar_title="in F_in",
                backend=backend,
            )
            images.append(np.asarray(image))
            rows.append([name, centre, method, int(ball.sum()), int((ball & far).sum()), f"{spread:.2e}",
                         f"{wide_spread:.2e}",
                         f"{reach:.2f}" if torch.isfinite(reach) else f"> {REACH}", count, image.backend])
        png = args.out / f"locality_{name}_{centre}.png"
        imsave(png, np.concatenate(images, 1))
        print(f"{spec} done", file=sys.stderr)
    write_report(args.out, "locality_pictures", command_line("locality_pictures.py", argv), [
        f"F_in = faces with a vertex at geodesic distance < {RADIUS} r_M by the plain heat method (left) and exact "
        f"(right), {count} flowlines per centre (v_LB with k = {k}, seed {args.seed}, the same fields on both sides), "
        f"t = 0.2 r_M, n = {SAMPLES}. Images: locality_<mesh>_<vertex>.png (mesh within {VIEW} r_M of the centre).",
        "",
        *markdown_table(["mesh", "centre", "F_in by", "|F_in|", f"faces of F_in > {REACH} r_M away", "spread / r_M",
                         f"spread, F_in to {REACH} r_M", "extent / r_M", "flowlines", "renderer"], rows),
    ])
    return rows


if __name__ == "__main__":
    main()
