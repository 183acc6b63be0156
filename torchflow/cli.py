"""The ``torchflow`` command line: ``demo``, ``flow MESH`` and ``info MESH``.

Every command prints a short summary on stdout, shows progress on stderr, and on a
missing, unreadable or broken mesh or a bad option prints one line on stderr and exits
with status 2 (no traceback).
"""
import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

FIELDS = ("lb", "grad-z", "rot-z")
METHODS = ("krylov", "taylor", "ode")
VIEWS = ("iso", "front", "back", "side", "top", "bottom")


class CommandError(Exception):
    """A problem to report in one line, with exit status 2."""


def _stages(names, quiet):
    """A tqdm bar over the named stages of a command (on stderr)."""
    from tqdm import tqdm

    return tqdm(total=len(names), desc=names[0], unit="step", disable=quiet, leave=False, file=sys.stderr)


def _advance(bar, next_name=None):
    bar.update(1)
    if next_name:
        bar.set_description(next_name)


def _load_mesh(path):
    from .mesh import TriMesh
    from .validation import MeshError

    try:
        return TriMesh.load(path)
    except FileNotFoundError as error:
        raise CommandError(str(error)) from None
    except MeshError as error:
        raise CommandError(f"{path}: {error}") from None
    except (OSError, UnicodeDecodeError, ValueError, IndexError) as error:
        raise CommandError(f"cannot read {path}: {error}") from None


def _make_field(mesh, name, seed, k):
    from . import fields

    if name == "lb":
        return fields.random_lb_field(mesh, k=min(k, mesh.n_vertices - 2), seed=seed)
    if name in ("grad-z", "rot-z"):
        v = fields.gradient(mesh, mesh.vertices[:, 2])
        if name == "rot-z":
            v = fields.rotate(mesh, v)
        return fields.normalize(mesh, v)[0]
    path = Path(name)
    if path.suffix != ".npy":
        raise CommandError(f"--field must be one of {', '.join(FIELDS)} or a .npy file, got {name!r}")
    if not path.is_file():
        raise CommandError(f"field file not found: {path}")
    try:
        values = np.load(path)
    except (OSError, ValueError) as error:
        raise CommandError(f"cannot read {path}: {error}") from None
    if values.shape != (mesh.n_faces, 3):
        raise CommandError(f"{path}: a field must have shape (|F|, 3) = ({mesh.n_faces}, 3), got {values.shape}")
    v = torch.from_numpy(np.asarray(values, dtype=np.float64)).to(mesh.dtype)
    if not bool(torch.isfinite(v).all()):
        raise CommandError(f"{path}: the field has NaN or inf values")
    return fields.normalize(mesh, fields.project(mesh, v))[0]


def _flow_and_render(mesh, args, mesh_label):
    from . import fields
    from .flowlines import flowlines

    if args.out:
        try:
            from .viz import render
        except ImportError as error:
            raise CommandError(f"rendering needs matplotlib ({error}): pip install 'torchflow[viz]', or pass --out ''") from None
    bar = _stages(["field", "exponential", "rendering"], args.quiet)
    clock = {}
    start = time.perf_counter()
    v = _make_field(mesh, args.field, args.seed, args.k)
    clock["field"] = time.perf_counter() - start
    _advance(bar, "exponential")
    t = args.t * mesh.characteristic_length
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = flowlines(mesh, v, t, args.n, method=args.method)
    clock["flow"] = time.perf_counter() - start
    _advance(bar, "rendering")
    backend = None
    if args.out:
        start = time.perf_counter()
        image = render(mesh, result, face_values=fields.norm(mesh, v), path=args.out, title=mesh_label,
                       colorbar_title="|v|", camera=args.view, up_axis=args.up)
        clock["render"] = time.perf_counter() - start
        backend = image.backend
    if args.save:
        result.save(args.save)
    _advance(bar)
    bar.close()
    info = result.info
    lines = [
        f"mesh: {mesh_label}: {mesh.n_vertices} vertices, {mesh.n_faces} faces, r_M = {mesh.characteristic_length:.4g}",
        f"field: {args.field}, normalized to unit mean norm ({clock['field']:.2f} s)",
        f"flow: t = {args.t:g} r_M = {t:.4g}, {result.n_samples} samples from every vertex ({clock['flow']:.2f} s)",
        f"solver: {info.method}, {info.matvecs} products with D_v"
        + (f", {info.accepted_steps} steps" if info.accepted_steps is not None else "")
        + (f", estimated error {info.error_estimate:.1e}" if info.error_estimate is not None else ""),
        f"escaped flowlines: {int(result.escaped.sum())}",
    ]
    lines += [f"warning: {w.message}" for w in caught]
    if args.out:
        lines.append(f"picture: {args.out} ({backend} backend, {clock['render']:.2f} s)")
    if args.save:
        lines.append(f"flowlines saved: {args.save}")
    print("\n".join(lines))


def _demo(args):
    from . import meshes

    builders = {"icosphere": lambda: meshes.icosphere(args.subdivisions), "torus": meshes.torus}
    mesh = builders[args.mesh]()
    label = f"{args.mesh} (built in)"
    _flow_and_render(mesh, args, label)


def _flow(args):
    mesh = _load_mesh(args.mesh)
    _flow_and_render(mesh, args, Path(args.mesh).name)


def _info(args):
    from .mesh import TriMesh
    from .validation import MeshError, mesh_report

    path = Path(args.mesh)
    if not path.is_file():
        raise CommandError(f"mesh file not found: {path}")
    try:
        mesh = TriMesh.load(path, validate=False)
        report = mesh_report(mesh.vertices, mesh.faces)
    except MeshError as error:
        raise CommandError(f"{path}: {error}") from None
    except (OSError, UnicodeDecodeError, ValueError, IndexError) as error:
        raise CommandError(f"cannot read {path}: {error}") from None
    print(f"{path.name}")
    print(report)


def _positive(kind):
    def parse(text):
        value = kind(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return value

    return parse


def _flow_options(parser, default_out):
    parser.add_argument("--field", default="lb", help="lb (random Laplace-Beltrami field), grad-z, rot-z, or a (|F|, 3) .npy file (default: lb)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random lb field (default: 0)")
    parser.add_argument("--k", type=_positive(int), default=100, help="eigenfunctions in the lb field (default: 100)")
    parser.add_argument("--t", type=float, default=0.1, help="flow time in units of r_M, negative flows backwards (default: 0.1)")
    parser.add_argument("--n", type=_positive(int), default=None, help="samples per flowline (default: 300 t / r_M, at least 2)")
    parser.add_argument("--method", choices=METHODS, default="krylov", help="exponential solver (default: krylov)")
    parser.add_argument("--out", type=lambda text: Path(text) if text else None, default=default_out,
                        help=f"PNG picture to write, '' for none (default: {default_out})")
    parser.add_argument("--save", type=Path, default=None, help="also save the flowlines (.npz, .ply, .obj or .vtk)")
    parser.add_argument("--view", choices=VIEWS, default="iso", help="camera of the picture (default: iso)")
    parser.add_argument("--up", choices=("z", "y"), default="z", help="the mesh's up axis, for the camera (default: z)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser():
    parser = argparse.ArgumentParser(prog="torchflow", description="Functional flowlines of tangent vector fields on triangle meshes.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = commands.add_parser("demo", help="flowlines of a random field on a built-in mesh, rendered to a PNG",
                               description="Flowlines from every vertex of a built-in mesh (no files needed) for a random Laplace-Beltrami field at t = 0.1 r_M, rendered to a PNG.")
    demo.add_argument("--mesh", choices=("icosphere", "torus"), default="icosphere", help="built-in mesh (default: icosphere)")
    demo.add_argument("--subdivisions", type=int, default=4, help="icosphere subdivisions: 4 gives 2562 vertices (default: 4)")
    _flow_options(demo, Path("demo.png"))
    demo.set_defaults(run=_demo)
    flow = commands.add_parser("flow", help="flowlines on a mesh file", description="Flowlines from every vertex of MESH (OBJ, OFF, PLY or STL).")
    flow.add_argument("mesh", metavar="MESH", help="mesh file")
    _flow_options(flow, Path("flowlines.png"))
    flow.set_defaults(run=_flow)
    info = commands.add_parser("info", help="validation report of a mesh file", description="Sizes, boundary, genus, components and defects of MESH, in plain words.")
    info.add_argument("mesh", metavar="MESH", help="mesh file")
    info.set_defaults(run=_info)
    return parser


def main(argv=None):
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except CommandError as error:
        print(f"torchflow {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
