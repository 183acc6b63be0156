"""The ``torchflow`` command line: ``demo``, ``flow MESH`` and ``info MESH``.

Every command prints a short summary on stdout (warnings included, in plain words) and
shows progress on stderr. A bad option, a missing, unreadable or broken mesh or field, an
output path that cannot be written, or a solve that would not fit in memory prints one
line on stderr and exits with status 2 (no traceback); all of these are checked before
the mesh is loaded where they can be. When every flowline escaped (NaN or beyond the
field's speed bound) nothing is written and the status is 1. Files are written under a
temporary name in their folder and renamed into place, so a failure leaves none behind.
SIGINT, SIGTERM and SIGHUP (Ctrl-C, ``timeout``, schedulers, ``docker stop``, a closed
terminal) stop a command the same way: the temporary file is removed, an older file of that
name is kept, one line goes to stderr and the status is 128 plus the signal's number.

The ``torchflow`` program (:func:`entry`, not :func:`main`, which tests and scripts may call
in their own process) turns on PyTorch's transparent-huge-page allocation
(``THP_MEM_ALLOC_ENABLE=1``) unless the environment sets it, and keeps the memory it frees
for its next allocations (:func:`torchflow.process_memory.keep_freed_memory`): at millions
of vertices every large temporary of the setup and every sparse product's buffer is a fresh
allocation, and their page faults cost as much as the work (2621442 vertices: see the
README's "Large meshes").
"""
import argparse
import contextlib
import math
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from .schemes import SCHEMES

FIELDS = ("lb", "grad-z", "rot-z")
METHODS = ("krylov", "taylor", "ode")
VIEWS = ("iso", "front", "back", "side", "top", "bottom")
PICTURE_SUFFIXES = (".png",)
FLOWLINE_SUFFIXES = (".npz", ".ply", ".obj", ".vtk")
#: icosphere(9) has 2621442 vertices; 10 would have 10.5 million and a basis of 32 GB.
MAX_SUBDIVISIONS = 9
#: The default --max-memory in GB: a larger solve is refused unless asked for.
DEFAULT_MAX_MEMORY_GB = 4.0
#: A .npy field whose tangential part is a smaller share of its mean norm is refused as normal.
NORMAL_FIELD_SHARE = 1e-6
#: The largest --max-memory in GB (a petabyte): beyond any machine, and far from float overflow in bytes.
MAX_MEMORY_GB = 1e6
#: Status when the command ran but no flowline came out usable.
NO_FLOWLINES_STATUS = 1


class CommandError(Exception):
    """A problem to report in one line, with exit status 2."""


#: Signals that stop the program as Ctrl-C does (``timeout``, schedulers, ``docker stop``, a closed terminal).
TERMINATION_SIGNALS = ("SIGTERM", "SIGHUP")


class _Terminated(BaseException):
    """A termination signal, raised where the program is (a BaseException, as KeyboardInterrupt)
    so that the writers' clean-up runs on the way out."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = signum


def _raise_terminated(signum, frame):
    raise _Terminated(signum)


@contextlib.contextmanager
def _terminations_raise():
    """While a command runs, SIGTERM and SIGHUP raise :class:`_Terminated` (main thread only).

    Signals that the caller set to be ignored or handled (``nohup``, a host program's own
    handler) are left as they are, and every handler is restored afterwards.
    """
    replaced = {}
    if threading.current_thread() is threading.main_thread():
        for name in TERMINATION_SIGNALS:
            number = getattr(signal, name, None)
            if number is not None and signal.getsignal(number) is signal.SIG_DFL:
                replaced[number] = signal.signal(number, _raise_terminated)
    try:
        yield
    finally:
        for number, previous in replaced.items():
            signal.signal(number, previous)


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in one line (the usage is one ``--help`` away)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _stages(names, quiet):
    """A tqdm bar over the named stages of a command (on stderr)."""
    from tqdm import tqdm

    return tqdm(total=len(names), desc=names[0], unit="step", disable=quiet, leave=False, file=sys.stderr)


def _advance(bar, next_name=None):
    bar.update(1)
    if next_name:
        bar.set_description(next_name)


@contextlib.contextmanager
def _reading(path):
    """Turn what reading a mesh file raises into one-line CommandErrors naming the file."""
    from .validation import MeshError

    try:
        yield
    except (FileNotFoundError, IsADirectoryError) as error:
        raise CommandError(str(error)) from None
    except MeshError as error:
        # The file readers' own messages start with the file's name (and line).
        named = str(error).startswith(str(path))
        raise CommandError(str(error) if named else f"{path}: {error}") from None
    except (OSError, UnicodeDecodeError, ValueError, IndexError) as error:
        raise CommandError(f"cannot read {path}: {error}") from None


def _load_mesh(path):
    from .mesh import TriMesh

    with _reading(path):
        return TriMesh.load(path)


def _check_output(option, path, suffixes, inputs):
    """Refuse an output path that cannot or must not be written, before any work is done."""
    if path.is_dir():
        raise CommandError(f"{option} {path} is a folder; give a file name, e.g. {path / ('flowlines' + suffixes[0])}")
    if path.suffix.lower() not in suffixes:
        raise CommandError(f"{option} {path}: the file name must end in {', '.join(suffixes)}")
    if path.exists() and not path.is_file():
        raise CommandError(f"{option} {path} exists and is not a regular file (a device or a pipe); choose another name")
    folder = path.parent
    if not folder.is_dir():
        raise CommandError(f"{option} {path}: the folder {folder} does not exist; create it first")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise CommandError(f"{option} {path}: no permission to write into the folder {folder}")
    if path.exists() and not os.access(path, os.W_OK):
        raise CommandError(f"{option} {path} exists and is read-only; choose another name")
    for what, source in inputs:
        # samefile also sees through hard links; resolve() covers a path that does not exist yet.
        if (source.exists() and path.exists() and os.path.samefile(source, path)) or path.resolve() == source.resolve():
            raise CommandError(f"{option} {path} is the {what}; it would be overwritten: choose another name")


def _check_outputs(args, inputs):
    if args.out:
        _check_output("--out", args.out, PICTURE_SUFFIXES, inputs)
    if args.save:
        _check_output("--save", args.save, FLOWLINE_SUFFIXES, inputs)
    if args.uncompressed and not (args.save and args.save.suffix.lower() == ".npz"):
        raise CommandError("--uncompressed applies to a .npz file given by --save")


def _field_file(name):
    """The .npy path of --field, checked, or None for the built-in fields."""
    if name in FIELDS:
        return None
    path = Path(name)
    if path.suffix.lower() != ".npy":
        raise CommandError(f"--field must be one of {', '.join(FIELDS)} or a .npy file, got {name!r}")
    if not path.is_file():
        raise CommandError(f"field file not found: {path}")
    return path


_FIELD_KINDS = {"c": "complex", "i": "integer", "u": "unsigned integer", "b": "boolean", "U": "text", "S": "bytes",
                "O": "Python object", "V": "structured", "M": "date", "m": "time-delta"}


def _read_field(mesh, path):
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as error:
        if "allow_pickle" in str(error):
            raise CommandError(f"{path}: the field holds Python objects, which are not read (unpickling can run "
                               "code); save a float array, e.g. np.save(path, np.asarray(v, dtype=np.float64))") from None
        raise CommandError(f"cannot read {path}: {error}") from None
    if not isinstance(values, np.ndarray):
        raise CommandError(f"{path}: a .npz archive, not a single (|F|, 3) array; save the field with np.save")
    if values.dtype.kind != "f":
        kind = _FIELD_KINDS.get(values.dtype.kind, str(values.dtype))
        raise CommandError(f"{path}: the field has {kind} values (dtype {values.dtype}); save real floating-point "
                           "vectors, e.g. np.save(path, v.astype(np.float64))")
    if values.shape != (mesh.n_faces, 3):
        raise CommandError(f"{path}: a field must have shape (|F|, 3) = ({mesh.n_faces}, 3), got {values.shape}")
    v = torch.from_numpy(np.asarray(values, dtype=np.float64)).to(mesh.dtype)
    if not bool(torch.isfinite(v).all()):
        raise CommandError(f"{path}: the field has NaN or inf values")
    return v


def _make_field(mesh, name, seed, k, cache_dir=None):
    from . import fields

    try:
        if name == "lb":
            return fields.random_lb_field(mesh, k=min(k, mesh.n_vertices - 2), seed=seed, cache_dir=cache_dir)
        if name in ("grad-z", "rot-z"):
            z = mesh.vertices[:, 2]
            v = fields.gradient(mesh, z)
            if name == "rot-z":
                v = fields.rotate(mesh, v)
            # The gradient's rounding is ~eps max|z| per edge length: a flat mesh gives noise.
            return fields.normalize(mesh, v, reference=float(z.abs().max()) / mesh.mean_edge_length)[0]
        v = _read_field(mesh, _field_file(name))
        tangential = fields.project(mesh, v)
        size = float(fields.norm(mesh, v).mean())
        share = float(fields.norm(mesh, tangential).mean()) / size if size > 0 else 0.0
        if 0 < share < NORMAL_FIELD_SHARE:
            # A normal field written with the mesh's file precision keeps a tangential part of
            # that precision (1e-8 for 8 decimals): noise, not a field, once normalized.
            raise ValueError(f"the field is normal to the surface: its tangential part is {share:.1e} of its size")
        return fields.normalize(mesh, tangential, reference=size)[0]
    except ValueError as error:
        hint = " (z is constant: a flat mesh in the xy plane has no grad-z; use --field lb)" if name in FIELDS[1:] else ""
        raise CommandError(f"--field {name}: {error}{hint}") from None


def _cache_words(args):
    """Where the lb field's eigenpairs are kept, for the summary (a cache that could not be written warned)."""
    if args.field != "lb":
        return ""
    if args.cache_dir is None:
        return "; --cache-dir DIR keeps its eigenpairs for the next run"
    if args.cache_dir.is_dir() and os.access(args.cache_dir, os.W_OK | os.X_OK):
        return f"; eigenpairs cached in {args.cache_dir}"
    return ""


def _solver_options(mesh, n, args):
    """The exponential's options under --max-memory: the Krylov basis gets what the samples leave.

    Raises a CommandError, before any work, when even a minimal basis does not fit.
    """
    from .expm.memory import MIN_BLOCKS, SolveMemoryError, check_solve_memory

    limit = args.max_memory * 1e9
    block = mesh.n_vertices * 3 * mesh.vertices.element_size()
    options = {}
    if args.method == "krylov":
        options["max_memory"] = max(limit - n * block, (MIN_BLOCKS + 1) * block)
    try:
        check_solve_memory(mesh.n_vertices, 3, n, mesh.dtype, mesh.device, method=args.method,
                           options=options, limit=limit)
    except SolveMemoryError as error:
        raise CommandError(f"{error}; on the command line: a smaller --n or --t, or a larger --max-memory "
                           f"(now {args.max_memory:g} GB)") from None
    return options


def _plain_words(caught):
    """The warnings of a run as summary lines; torch's own notices are dropped."""
    from .expm import ExpmOverflowWarning
    from .flow import FlowlineEscapeWarning
    from .operators import NonTangentFieldWarning
    from .schemes import SchemeWarning
    from .validation import MeshWarning

    lines = []
    for record in caught:
        message, category = str(record.message), record.category
        if "Sparse CSR tensor support is in beta" in message:
            continue  # about torch's API, not about this run
        if issubclass(category, (FlowlineEscapeWarning, SchemeWarning)):
            continue  # the escaped-flowlines and scheme lines say it
        if issubclass(category, MeshWarning):
            lines.append(f"note: the mesh has {message}")
        elif issubclass(category, ExpmOverflowWarning):
            lines.append("note: the exponential overflowed (NaN or inf samples): the field is too fast for this "
                         "mesh's triangles; try a smaller --t, or repair the mesh (torchflow info MESH)")
        elif issubclass(category, NonTangentFieldWarning):
            where = message.split(" (")[0].replace("v is not tangent on ", "")
            lines.append(f"note: the field has a normal part beyond rounding on {where} (typically near-degenerate "
                         "ones); the flow ignores that part")
        else:
            lines.append(f"note: {message}")
    return list(dict.fromkeys(lines))


@contextlib.contextmanager
def _writing(option, path):
    """A failed write (disk full, a folder gone read-only) as one line; the writers leave no partial file."""
    try:
        yield
    except OSError as error:
        raise CommandError(f"{option} {path}: the write failed and nothing was left behind: {error.strerror or error}") from None


def _flow_and_render(mesh, args, mesh_label):
    from . import fields
    from .flow import flowlines
    from .ordering import renumbering_pays
    from .time_grid import default_sample_count

    if args.out:
        try:
            from .viz import render
        except ImportError as error:
            raise CommandError(f"rendering needs matplotlib ({error}): pip install 'torchflow[viz]', or pass --out ''") from None
        except ValueError as error:
            # matplotlib refuses an unknown backend in its environment variable at import.
            raise CommandError(f"matplotlib cannot start: {str(error).split(';')[0]} (environment MPLBACKEND="
                               f"{os.environ.get('MPLBACKEND', '')!r}); unset it or set MPLBACKEND=Agg, or pass --out ''") from None
    t = args.t * mesh.characteristic_length
    n = default_sample_count(mesh, t) if args.n is None else args.n
    options = _solver_options(mesh, n, args)
    field_stage = "field"
    if args.field == "lb":
        # The eigenpairs are the slow part on a large mesh (minutes at millions of vertices).
        field_stage = f"field: {min(args.k, mesh.n_vertices - 2)} Laplace-Beltrami eigenpairs"
    bar = _stages([field_stage, "exponential", "rendering"], args.quiet)
    clock = {}
    start = time.perf_counter()
    v = _make_field(mesh, args.field, args.seed, args.k, args.cache_dir)
    clock["field"] = time.perf_counter() - start
    _advance(bar, "exponential")
    start = time.perf_counter()
    result = flowlines(mesh, v, t, n, method=args.method, scheme=args.scheme, **options)
    clock["flow"] = time.perf_counter() - start
    escaped = int(result.escaped.sum())
    usable = escaped < mesh.n_vertices
    _advance(bar, "rendering")
    picture = None
    if args.out and usable:
        from .viz.rendering import DEFAULT_MAX_LINES

        start = time.perf_counter()
        with _writing("--out", args.out):
            image = render(mesh, result, face_values=fields.norm(mesh, v), path=args.out, title=mesh_label,
                           colorbar_title="|v|", camera=args.view, up_axis=args.up)
        drawn = min(DEFAULT_MAX_LINES, mesh.n_vertices)
        shown = f"all {drawn} flowlines" if drawn == mesh.n_vertices else (
            f"{drawn} of {mesh.n_vertices} flowlines, a random subset")
        picture = f"picture: {args.out} ({shown}; {image.backend} backend, {time.perf_counter() - start:.2f} s)"
    if args.save and usable:
        with _writing("--save", args.save):
            result.save(args.save, compress=not args.uncompressed)
    _advance(bar)
    bar.close()
    info = result.info
    lines = [
        f"mesh: {mesh_label}: {mesh.n_vertices} vertices, {mesh.n_faces} faces, r_M = {mesh.characteristic_length:.4g}",
        *(f"note: {note}" for note in mesh.load_notes),
        *([f"note: {_order_line(mesh)}"] if renumbering_pays(mesh) else []),
        f"field: {args.field}, normalized to unit mean norm ({clock['field']:.2f} s{_cache_words(args)})",
        f"flow: t = {args.t:g} r_M = {t:.4g}, {result.n_samples} samples from every vertex ({clock['flow']:.2f} s)",
        f"scheme: {result.scheme.scheme} ({result.scheme.reason})",
        f"solver: {info.method}, {info.matvecs} products with " + ("D_v" if result.scheme.scheme == "thesis" else "S_v")
        + (f", {info.accepted_steps} steps" if info.accepted_steps is not None else "")
        + (f", estimated error {info.error_estimate:.1e}" if info.error_estimate is not None else "")
        + (f"; Krylov basis of at most {info.krylov_m_max} blocks to fit --max-memory"
           if (info.krylov_m_max_reason or "").startswith("memory") else ""),
        f"escaped flowlines: {escaped}"
        + (f" of {mesh.n_vertices} (NaN, or further than the field's speed allows: the flow blew up, typically on "
           "folded or very irregular triangles)" if escaped else ""),
    ]
    return lines, usable, picture


def _report(lines, args, usable, picture, caught):
    lines = lines + _plain_words(caught)
    if picture:
        lines.append(picture)
    if usable and args.save:
        lines.append(f"flowlines saved: {args.save}")
    print("\n".join(lines))


def _run_flow(args, load_mesh, label, inputs):
    """Check the outputs, load, flow, write, report; the exit status."""
    _check_outputs(args, inputs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh = load_mesh()
        lines, usable, picture = _flow_and_render(mesh, args, label)
    _report(lines, args, usable, picture, caught)
    if not usable:
        print(f"torchflow {args.command}: error: every flowline escaped (NaN, or beyond the field's speed bound): "
              "nothing was written; try a smaller --t, another field, or repair the mesh", file=sys.stderr)
        return NO_FLOWLINES_STATUS
    return 0


def _demo(args):
    from . import meshes

    builders = {"icosphere": lambda: meshes.icosphere(args.subdivisions), "torus": meshes.torus}
    return _run_flow(args, builders[args.mesh], f"{args.mesh} (built in)", _field_inputs(args))


def _field_inputs(args):
    path = _field_file(args.field)
    return [] if path is None else [("--field file", path)]


def _flow(args):
    inputs = [("input mesh", Path(args.mesh))] + _field_inputs(args)
    return _run_flow(args, lambda: _load_mesh(args.mesh), Path(args.mesh).name, inputs)


def _info(args):
    from .mesh import TriMesh
    from .validation import mesh_report

    path = Path(args.mesh)
    with _reading(path):
        mesh = TriMesh.load(path, validate=False)
        report = mesh_report(mesh.vertices, mesh.faces)
    print(f"{path.name}")
    for note in mesh.load_notes:
        print(f"note: {note}")
    print(report)
    print(_order_line(mesh))
    return 0


def _order_line(mesh):
    """The vertex order in plain words, with the advice to renumber where that pays."""
    from .ordering import SCATTERED_GAP, median_index_gap, renumbering_pays

    gap = median_index_gap(mesh.faces)
    line = f"vertex order: neighbours {gap} indices apart (median over the edges)"
    if renumbering_pays(mesh, gap):
        return line + (" — scattered: at this size torchflow.spatially_ordered(mesh) renumbers it for faster "
                       "products (2.4x at 2.6M vertices)")
    return line + (" — local" if gap <= SCATTERED_GAP else " — scattered, but the mesh is small enough for it not to matter")


def _number(kind, low=None, high=None, *, finite=False, nonzero=False, what=None):
    """An argparse type: ``kind(text)`` within [low, high], finite / nonzero when asked."""
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {what or ('an integer' if kind is int else 'a number')}, got {text!r}") from None
        if finite and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be finite, got {text}")
        if nonzero and value == 0:
            raise argparse.ArgumentTypeError(f"must not be 0 (a flow of length 0 has nothing to show), got {text}")
        if low is not None and not value >= low or high is not None and not value <= high:
            bounds = f"between {low} and {high}" if high is not None else f"at least {low}"
            raise argparse.ArgumentTypeError(f"must be {what or bounds}, got {text}")
        return value

    return parse


def _flow_options(parser, default_out):
    parser.add_argument("--field", default="lb", help="lb (random Laplace-Beltrami field), grad-z, rot-z, or a (|F|, 3) .npy file of floats (default: lb)")
    parser.add_argument("--seed", type=_number(int, 0), default=0, help="seed of the random lb field, 0 or more (default: 0)")
    parser.add_argument("--k", type=_number(int, 1), default=100, help="eigenfunctions in the lb field (default: 100)")
    parser.add_argument("--t", type=_number(float, finite=True, nonzero=True), default=0.1,
                        help="flow time in units of r_M, finite and nonzero, negative flows backwards (default: 0.1)")
    parser.add_argument("--n", type=_number(int, 2, what="at least 2 (the start and the end)"), default=None,
                        help="samples per flowline (default: 300 t / r_M, at least 2)")
    parser.add_argument("--method", choices=METHODS, default="krylov", help="exponential solver (default: krylov)")
    parser.add_argument("--scheme", choices=SCHEMES, default="auto",
                        help="derivation: thesis (D_v), stable (monotone, cannot blow up), auto (thesis where its flow "
                             "stays bounded, else stable; default)")
    parser.add_argument("--max-memory", type=_number(float, 1e-3, MAX_MEMORY_GB, what=f"a positive number of GB, at most {MAX_MEMORY_GB:g}"),
                        default=DEFAULT_MAX_MEMORY_GB,
                        help=f"refuse a solve needing more GB than this for samples and basis (default: {DEFAULT_MAX_MEMORY_GB:g})")
    parser.add_argument("--out", type=lambda text: Path(text) if text else None, default=default_out,
                        help=f"PNG picture to write, '' for none (default: {default_out})")
    parser.add_argument("--save", type=Path, default=None, help="also save the flowlines (.npz, .ply, .obj or .vtk)")
    parser.add_argument("--uncompressed", action="store_true",
                        help="write the --save .npz without compression: about 15x faster, 1.7x larger")
    parser.add_argument("--view", choices=VIEWS, default="iso", help="camera of the picture (default: iso)")
    parser.add_argument("--up", choices=("z", "y"), default="z", help="the mesh's up axis, for the camera (default: z)")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="keep the lb field's eigenpairs in this folder between runs (keyed by a hash of the mesh)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser():
    parser = _Parser(prog="torchflow", description="Functional flowlines of tangent vector fields on triangle meshes.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    demo = commands.add_parser("demo", help="flowlines of a random field on a built-in mesh, rendered to a PNG",
                               description="Flowlines from every vertex of a built-in mesh (no files needed) for a random Laplace-Beltrami field at t = 0.1 r_M, rendered to a PNG.")
    demo.add_argument("--mesh", choices=("icosphere", "torus"), default="icosphere", help="built-in mesh (default: icosphere)")
    demo.add_argument("--subdivisions", type=_number(int, 0, MAX_SUBDIVISIONS), default=4,
                      help=f"icosphere subdivisions, 0 to {MAX_SUBDIVISIONS}: 4 gives 2562 vertices (default: 4)")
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
        with _terminations_raise():
            return args.run(args)
    except (KeyboardInterrupt, _Terminated) as stop:
        number = stop.signum if isinstance(stop, _Terminated) else signal.SIGINT
        print(f"torchflow {args.command}: stopped by {signal.Signals(number).name}; no partial file was left behind",
              file=sys.stderr)
        return 128 + int(number)
    except CommandError as error:
        message = str(error)
    except MemoryError as error:
        message = f"out of memory: {error or 'an allocation failed'}"
    except RuntimeError as error:
        if "alloc" not in str(error) and "out of memory" not in str(error):
            raise
        message = f"out of memory: {str(error).splitlines()[0]}"
    print(f"torchflow {args.command}: error: {message}", file=sys.stderr)
    return 2


def entry():
    """The ``torchflow`` program: :func:`main` with huge-page allocation on and freed memory kept (see the module notes)."""
    from .process_memory import keep_freed_memory

    # Read by torch at its first CPU allocation, which no import before this one makes.
    os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
    keep_freed_memory()
    sys.exit(main())


if __name__ == "__main__":
    entry()
