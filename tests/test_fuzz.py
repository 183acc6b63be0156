"""Property-based fuzzing of what users hand the library: mesh files, arguments, output paths.

The property, for every call: it returns a result or raises an exception its docstring documents
(TypeError, ValueError and its subclass MeshError; FileNotFoundError / IsADirectoryError for
missing paths; SolveMemoryError, a MemoryError, where flowlines and expm_multiply refuse an output
that cannot fit; IndexError for the tracer's out-of-range seeds). Never another exception, never a
hang (the hypothesis deadline, and an alarm that stops a call running far past it), and a writer
leaves the complete file or nothing. Inputs are mutations of valid values: truncated, flipped and
padded mesh files; tensors of other dtypes, shapes, layouts and containers; NaN, inf, huge and
negative numbers; junk of other types.

Profiles are in tests/conftest.py: a small derandomized one by default, 500 examples a test with
TORCHFLOW_HYPOTHESIS_PROFILE=nightly. Each defect the fuzzing found is kept as an explicit
``@example`` of its test, shrunk by hand to a minimal call.
"""
import contextlib
import math
import os
import re
import signal
import struct
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import torchflow as tf
from torchflow import Flowlines, TraceResult, TriMesh, meshes
from torchflow.expm import SolveMemoryError
from torchflow.operators import CovariantDerivative

# ---------------------------------------------------------------------------- the property
#: What each API documents (MeshError is a ValueError, so ValueError covers it).
ARGUMENT_ERRORS = (TypeError, ValueError)
LOAD_ERRORS = ARGUMENT_ERRORS + (FileNotFoundError, IsADirectoryError)
SOLVE_ERRORS = ARGUMENT_ERRORS + (SolveMemoryError,)
TRACE_ERRORS = ARGUMENT_ERRORS + (IndexError,)


def solve_outcome(call, arguments):
    """:func:`outcome` for a solve: also the RuntimeError that ``method="ode"`` documents (torchdiffeq's failures)."""
    try:
        return outcome(call, SOLVE_ERRORS)
    except RuntimeError as error:
        if arguments.get("method") != "ode" or not str(error).startswith("torchdiffeq"):
            raise
        return None


class Hang(Exception):
    """A call ran far past the hypothesis deadline: hypothesis only measures a call once it returns."""


def _hang_seconds():
    deadline = settings.default.deadline
    return 30.0 if deadline is None else 2.5 * deadline.total_seconds()


@contextlib.contextmanager
def stopped_if_hanging(seconds):
    """Raise :class:`Hang` in the calling thread after ``seconds`` (POSIX main thread; else no limit).

    An alarm set before (pytest-timeout's) is put back afterwards, less the time spent here.
    """
    if not hasattr(signal, "setitimer") or threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise Hang(f"still running after {seconds:g} s")

    handler = signal.signal(signal.SIGALRM, stop)
    start = time.monotonic()
    delay, interval = signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, handler)
        if delay:
            signal.setitimer(signal.ITIMER_REAL, max(delay - (time.monotonic() - start), 1e-3), interval)


def outcome(call, documented):
    """``call()``'s result, or None when it raised one of ``documented``; anything else propagates.

    Warnings are the library's way of reporting repairs: silenced here, for this call only.
    """
    with warnings.catch_warnings(), stopped_if_hanging(_hang_seconds()):
        warnings.simplefilter("ignore")
        try:
            return call()
        except documented:
            return None


# ---------------------------------------------------------------------------- meshes and values
ICO0 = meshes.icosphere(0)  # 12 vertices, 20 faces, float64
ICO1 = meshes.icosphere(1, dtype=torch.float32)  # 42 vertices, 80 faces
MESHES = (ICO0, ICO1)
NOT_MESHES = (None, "icosphere", 0, ICO0.vertices, ICO0.to_trimesh())


def tangent_field(mesh, seed=0):
    generator = torch.Generator().manual_seed(seed)
    v = torch.randn(mesh.n_faces, 3, generator=generator, dtype=torch.float64).to(mesh.dtype)
    normals = mesh.face_normals
    return v - (v * normals).sum(1, keepdim=True) * normals


ICO0_FIELD = tangent_field(ICO0)
ICO0_OPERATOR = CovariantDerivative.of(ICO0)(ICO0_FIELD)  # (12, 12) sparse CSR, float64

NASTY_FLOATS = (0.0, -0.0, 1.0, -1.0, 0.5, 5e-324, 1e-300, 1e-30, 1e30, 1e200, 1e300, 1e308, -1e308,
                math.inf, -math.inf, math.nan)
NASTY_INTS = (0, 1, 2, 3, -1, -2, 2**31, 2**63 - 1, 2**63, -2**63, 10**30, -10**30)
JUNK = (None, True, False, "", "x", "1", b"1", [], [1.0], (1, 2), {}, 1j, np.float64("nan"), np.array(1.0),
        torch.tensor(1.0), torch.tensor([1.0, 2.0]))
some_floats = st.one_of(st.floats(-3, 3), st.sampled_from(NASTY_FLOATS))
junk = st.sampled_from(JUNK)


def wrong_arguments(names):
    """Which of the ``names`` a call gets wrong: none, one or two (the others are valid)."""
    return st.sets(st.sampled_from(names), max_size=2)


def _columns(x, count):
    """x with its last axis cut or padded (by repeating the first column) to ``count``."""
    if x.ndim == 0:
        return x
    if x.shape[-1] >= count:
        return x[..., :count]
    return torch.cat([x] + [x[..., :1]] * (count - x.shape[-1]), dim=-1)


def _to_numpy(x):
    x = x.detach()
    if x.layout != torch.strided:
        x = x.to_dense()
    return (x.float() if x.dtype == torch.bfloat16 else x).numpy()


#: Changes of a tensor, by stage: at most one of each stage, in stage order.
FORMS = {
    # shape
    "first row": (0, lambda x: x[:1]),
    "no rows": (0, lambda x: x[:0]),
    "all but one row": (0, lambda x: x[:-1]),
    "one more row": (0, lambda x: torch.cat([x, x[:1]]) if x.ndim else x),
    "flat": (0, lambda x: x.reshape(-1)),
    "batched": (0, lambda x: x[None]),
    "two columns": (0, lambda x: _columns(x, 2)),
    "four columns": (0, lambda x: _columns(x, 4)),
    "no columns": (0, lambda x: _columns(x, 0)),
    "transposed": (0, lambda x: x.t() if x.ndim == 2 else x),
    "0-d": (0, lambda x: x.reshape(-1)[0] if x.numel() else x.sum()),
    # dtype
    "float32": (1, lambda x: x.float()),
    "float64": (1, lambda x: x.double()),
    "float16": (1, lambda x: x.half()),
    "bfloat16": (1, lambda x: x.bfloat16()),
    "int64": (1, lambda x: x.long()),
    "int32": (1, lambda x: x.int()),
    "uint8": (1, lambda x: x.to(torch.uint8)),
    "bool": (1, lambda x: x.bool()),
    "complex128": (1, lambda x: x.to(torch.complex128)),
    # layout and autograd
    "sparse": (2, lambda x: x.to_sparse()),
    "sparse CSR": (2, lambda x: x.to_sparse_csr() if x.ndim == 2 else x.to_sparse()),
    "non-contiguous": (2, lambda x: x.t().contiguous().t() if x.ndim == 2 else x.flip(0) if x.ndim else x),
    "expanded": (2, lambda x: x[:1].expand_as(x) if x.ndim and len(x) else x),
    "requires grad": (2, lambda x: x.detach().clone().requires_grad_() if x.is_floating_point() else x),
    # container
    "numpy": (3, _to_numpy),
    "list": (3, lambda x: _to_numpy(x).tolist()),
    "tuple of rows": (3, lambda x: tuple(_to_numpy(x).tolist()) if x.ndim else x.item()),
}
form_names = st.lists(st.sampled_from(sorted(FORMS)), min_size=1, max_size=2)


def reshaped(x, names):
    """Apply the named :data:`FORMS` to tensor ``x`` (in stage order, one per stage)."""
    staged = {}
    for name in names:
        staged.setdefault(FORMS[name][0], FORMS[name][1])
    for stage in sorted(staged):
        x = staged[stage](x)
    return x


@st.composite
def variants(draw, value):
    """``value`` (a tensor) changed: by one or two :data:`FORMS`, scaled by a nasty float, or junk."""
    change = draw(st.sampled_from(["forms", "forms", "scaled", "junk"]))
    if change == "junk":
        return draw(junk)
    if change == "scaled" and value.is_floating_point():
        return value * draw(st.sampled_from(NASTY_FLOATS))
    return reshaped(value, draw(form_names))


@st.composite
def face_fields(draw, mesh, wrong=False):
    """A face field of ``mesh``: tangent, normal, zero or random; changed by :func:`variants` if ``wrong``."""
    kind = draw(st.sampled_from(["tangent", "normal", "zero", "random"]))
    seed = draw(st.integers(0, 3))
    v = {
        "tangent": lambda: tangent_field(mesh, seed),
        "normal": lambda: mesh.face_normals.clone(),
        "zero": lambda: torch.zeros(mesh.n_faces, 3, dtype=mesh.dtype),
        "random": lambda: torch.randn(mesh.n_faces, 3, generator=torch.Generator().manual_seed(seed)).to(mesh.dtype),
    }[kind]()
    return draw(variants(v)) if wrong else v


def options(choices, most=2):
    """Up to ``most`` keyword arguments drawn from ``choices`` {name: strategy}."""
    return st.lists(st.sampled_from(sorted(choices)), max_size=most, unique=True).flatmap(
        lambda names: st.fixed_dictionaries({name: choices[name] for name in names})
    )


# ---------------------------------------------------------------------------- mesh files
TET_VERTICES = ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
TET_FACES = ((0, 2, 1), (0, 1, 3), (0, 3, 2), (1, 2, 3))


def _obj():
    return "".join(
        [f"v {x:g} {y:g} {z:g}\n" for x, y, z in TET_VERTICES]
        + [f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in TET_FACES]
    ).encode()


def _obj_rich():
    """A square pyramid with comments, texture coordinates, normals, a quad, relative indices: the line reader."""
    return (
        b"# pyramid\nmtllib none.mtl\no pyramid\n"
        b"v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 0.5 1\n"
        b"vt 0 0\nvt 1 0\nvt 1 1\nvn 0 0 -1\n\n"
        b"f 1/1/1 4/2/1 3/3/1 2/1/1\n"
        b"f 1//1 2//1 5//1\nf -4 -3 -1\nf 3 4 5\ns off\nf 4/1 1/2 5/3\n"
    )


def _off():
    return (
        "OFF\n4 4 0\n" + "".join(f"{x:g} {y:g} {z:g}\n" for x, y, z in TET_VERTICES)
        + "".join(f"3 {a} {b} {c}\n" for a, b, c in TET_FACES)
    ).encode()


def _off_rich():
    """The pyramid as OFF with comments, blank lines, counts on their own line and a quad."""
    return (
        b"OFF # pyramid\n\n5 5 8\n# vertices\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n0.5 0.5 1\n\n"
        b"4 0 3 2 1\n3 0 1 4\n3 1 2 4 # a comment\n3 2 3 4\n3 3 0 4\n"
    )


def _ply_header(fmt, extra_vertex="", index="uchar int vertex_indices"):
    return (
        f"ply\nformat {fmt} 1.0\ncomment tetrahedron\nelement vertex 4\nproperty float x\nproperty float y\n"
        f"property float z\n{extra_vertex}element face 4\nproperty list {index}\nend_header\n"
    ).encode()


def _ply_ascii():
    return _ply_header("ascii") + "".join(
        [f"{x:g} {y:g} {z:g}\n" for x, y, z in TET_VERTICES] + [f"3 {a} {b} {c}\n" for a, b, c in TET_FACES]
    ).encode()


def _ply_ascii_rich():
    extra = "property float nx\nproperty uchar red\n"
    return _ply_header("ascii", extra, "uchar uint vertex_index") + "".join(
        [f"{x:g} {y:g} {z:g} 0.5 255\n" for x, y, z in TET_VERTICES] + [f"3 {a} {b} {c}\n" for a, b, c in TET_FACES]
    ).encode()


def _ply_binary(endian):
    fmt = "binary_little_endian" if endian == "<" else "binary_big_endian"
    body = b"".join(struct.pack(endian + "3f", *p) for p in TET_VERTICES)
    body += b"".join(struct.pack(endian + "B3i", 3, *f) for f in TET_FACES)
    return _ply_header(fmt) + body


def _triangles():
    return [[TET_VERTICES[i] for i in face] for face in TET_FACES]


def _stl_ascii():
    facets = "".join(
        " facet normal 0 0 0\n  outer loop\n" + "".join(f"   vertex {x:g} {y:g} {z:g}\n" for x, y, z in corners)
        + "  endloop\n endfacet\n"
        for corners in _triangles()
    )
    return f"solid tetrahedron\n{facets}endsolid tetrahedron\n".encode()


def _stl_binary():
    facets = b"".join(
        struct.pack("<12fH", 0.0, 0.0, 0.0, *[c for corner in corners for c in corner], 0) for corners in _triangles()
    )
    return b"binary tetrahedron".ljust(80, b" ") + struct.pack("<I", len(TET_FACES)) + facets


#: Small valid files of every reader, (suffix, bytes); each loads (test_the_valid_files_load).
VALID_FILES = (
    (".obj", _obj()), (".obj", _obj_rich()), (".off", _off()), (".off", _off_rich()),
    (".ply", _ply_ascii()), (".ply", _ply_ascii_rich()), (".ply", _ply_binary("<")), (".ply", _ply_binary(">")),
    (".stl", _stl_ascii()), (".stl", _stl_binary()),
)

JUNK_LINES = (
    b"f 1 2 99999999999999999999", b"f 1 2 -99999999999999999999", b"f 0 0 0", b"f 1 2", b"f", b"v", b"v 1 2",
    b"v nan inf -inf", b"v 1e308 1e308 1e308", b"v 1e400 0 0", b"v -1e308 1e308 0", b"f 1/2/3 4//5 6", b"f a b c",
    b"3 0 1 99999999999999999999", b"-3 0 1 2", b"2 0 1", b"99999999999999999999 0 1 2", b"4 0 1 2",
    b"element vertex -1", b"element face 99999999999", b"element vertex 18446744073709551616",
    b"property float y", b"property list uchar int vertex_indices", b"property double w", b"end_header",
    b"format binary_big_endian 1.0", b"facet normal 0 0 0", b"outer loop", b"vertex 1 2", b"vertex nan 0 0",
    b"endloop", b"endfacet", b"endsolid", b"solid", b"OFF", b"#", b"", "é ü 中文 🙂 \u202e".encode(),
    b"\x00\xff\xfe", b"\r", b"\t\t",
)
NASTY_TOKENS = (
    b"nan", b"-nan", b"inf", b"-inf", b"1e308", b"-1e308", b"1e400", b"1e-400", b"99999999999999999999",
    b"-99999999999999999999", b"2147483648", b"-2147483649", b"9223372036854775808", b"18446744073709551616",
    b"-1", b"0", b"-0", b"1.5", b"", b"x", b"0x10", b"1_0", b"+1", b"1e5", "\u0663".encode(), b"\xff",
)
RENAMES = (
    (b" y\n", b" w\n"), (b" x\n", b" \n"), (b"float", b"double"), (b"float", b"int"), (b" int ", b" uint "),
    (b"uchar", b"char"), (b"uchar", b"int"), (b"vertex_indices", b"vertex_index"), (b"vertex_indices", b"junk"),
    (b"list", b"float"), (b"binary_little_endian", b"binary_big_endian"), (b"ascii", b"binary_little_endian"),
    (b"binary_little_endian", b"ascii"), (b"OFF", b"COFF"), (b"OFF", b"NOFF"), (b"OFF", b"OF"), (b"solid", b"SOLID"),
    (b"facet", b"facets"), (b"endloop", b""), (b"vertex", b"vert"), (b"\n", b"\r\n"), (b"\n", b"\r"), (b" ", b"\t"),
    (b"v ", b"vn "), (b"f ", b"l "), (b"element face", b"element edge"), (b"element vertex", b"element face"),
)
LINE_STARTS = (b"property", b"element", b"format", b"end_header", b"ply", b"comment", b"v ", b"f ", b"vt", b"OFF",
               b"3 ", b"solid", b"facet", b"outer", b"vertex", b"endloop", b"endfacet", b"endsolid")
#: Binary fields to overwrite with: float32 and int32 extremes, a float64, a short write.
PACKED = tuple(struct.pack("<f", x) for x in (math.nan, math.inf, -math.inf, 3.4e38, -0.0, 1e-45)) + tuple(
    struct.pack("<i", x) for x in (-1, 2**31 - 1, -2**31, 4, 1000)
) + (struct.pack(">i", -1), struct.pack("<I", 2**32 - 1), struct.pack("<d", 1e308), b"\xff", b"\x00" * 12)
_NUMBER = re.compile(rb"[-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?")


def _mutate(data, mutation):
    """Apply one mutation (kind, argument, position in [0, 1)) to the bytes of a file."""
    kind, argument, where = mutation
    lines = data.split(b"\n")
    line = min(int(where * len(lines)), len(lines) - 1)
    if kind == "truncate":
        return data[: int(where * len(data))]
    if kind == "flip":
        if not data:
            return data
        at = min(int(where * len(data)), len(data) - 1)
        return data[:at] + bytes([data[at] ^ argument]) + data[at + 1:]
    if kind == "insert line":
        return b"\n".join(lines[:line] + [argument] + lines[line:])
    if kind == "delete line":
        return b"\n".join(lines[:line] + lines[line + 1:])
    if kind == "duplicate line":
        return b"\n".join(lines[: line + 1] + lines[line:])
    if kind == "delete line starting":
        matching = [i for i, text in enumerate(lines) if text.lstrip().startswith(argument)]
        if not matching:
            return data
        drop = matching[min(int(where * len(matching)), len(matching) - 1)]
        return b"\n".join(lines[:drop] + lines[drop + 1:])
    if kind == "replace number":
        numbers = list(_NUMBER.finditer(data))
        if not numbers:
            return data
        found = numbers[min(int(where * len(numbers)), len(numbers) - 1)]
        return data[: found.start()] + argument + data[found.end():]
    if kind == "rename":
        old, new = argument
        return data.replace(old, new, 1) if where < 0.5 else data.replace(old, new)
    if kind == "overwrite":
        at = int(where * len(data))
        return data[:at] + argument + data[at + len(argument):]
    raise AssertionError(kind)


where = st.floats(0, 1, exclude_max=True)
mutations = st.one_of(
    st.tuples(st.just("truncate"), st.none(), where),
    st.tuples(st.just("flip"), st.integers(1, 255), where),
    st.tuples(st.just("insert line"), st.sampled_from(JUNK_LINES) | st.text(max_size=12).map(str.encode), where),
    st.tuples(st.just("delete line"), st.none(), where),
    st.tuples(st.just("duplicate line"), st.none(), where),
    st.tuples(st.just("delete line starting"), st.sampled_from(LINE_STARTS), where),
    st.tuples(st.just("replace number"), st.sampled_from(NASTY_TOKENS), where),
    st.tuples(st.just("rename"), st.sampled_from(RENAMES), where),
    st.tuples(st.just("overwrite"), st.sampled_from(PACKED), where),
)
#: The readers pick the format by the suffix, in any case.
suffix_case = st.sampled_from([str.lower, str.upper, str.title])


@st.composite
def mutated_files(draw):
    suffix, data = draw(st.sampled_from(VALID_FILES))
    for mutation in draw(st.lists(mutations, min_size=1, max_size=4)):
        data = _mutate(data, mutation)
    return draw(suffix_case)(suffix), data


random_files = st.tuples(
    st.sampled_from([".obj", ".off", ".ply", ".stl", ".OBJ", ".Ply"]),
    st.one_of(
        st.binary(max_size=300),
        st.text(max_size=200).map(lambda text: text.encode("utf-8", "surrogatepass")),
        st.sampled_from([b"ply\n", b"OFF\n", b"solid\n", b"v 0 0 0\n"]).flatmap(
            lambda head: st.binary(max_size=200).map(lambda tail: head + tail)
        ),
    ),
)


def test_the_valid_files_load():
    """The files the mutations start from are valid: every failure below is the mutation's."""
    with tempfile.TemporaryDirectory() as folder:
        for number, (suffix, data) in enumerate(VALID_FILES):
            path = Path(folder) / f"mesh{number}{suffix}"
            path.write_bytes(data)
            mesh = TriMesh.load(path)
            assert mesh.n_faces in (4, 6) and mesh.is_closed


# PLY without a y property: trimesh's KeyError ('y')
@example(file=(".ply", b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float z\n"
                       b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0\n1 0\n0 1\n3 0 1 2\n"))
# PLY with an unknown property type: trimesh's KeyError ('weird')
@example(file=(".ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty weird x\nend_header\n0\n"))
# a PLY header cut short: trimesh's IndexError (list index out of range)
@example(file=(".ply", b"ply\n"))
@example(file=(".ply", _ply_binary("<")[:30]))
# OBJ and OFF indices beyond int64: OverflowError (Python int too large to convert to C long)
@example(file=(".obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999\n"))
@example(file=(".obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 -99999999999999999999\n"))
@example(file=(".off", b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 99999999999999999999\n"))
@given(file=st.one_of(mutated_files(), random_files))
def test_load_returns_a_mesh_or_raises_a_documented_error(file):
    suffix, data = file
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"mesh{suffix}"
        path.write_bytes(data)
        mesh = outcome(lambda: TriMesh.load(path), LOAD_ERRORS)
    if mesh is not None:
        assert isinstance(mesh, TriMesh)
        assert bool(torch.isfinite(mesh.vertices).all())
        assert 0 <= int(mesh.faces.min()) and int(mesh.faces.max()) < mesh.n_vertices


names = st.text(st.characters(exclude_characters="/\x00"), max_size=12)


@given(name=names, suffix=st.sampled_from(["", ".obj", ".OFF", ".Ply", ".stl", ".txt"]), as_string=st.booleans())
def test_load_names_a_missing_file_or_a_folder(name, suffix, as_string):
    with tempfile.TemporaryDirectory() as folder:
        missing = Path(folder) / "missing" / f"{name}{suffix}"
        with pytest.raises(FileNotFoundError):
            TriMesh.load(str(missing) if as_string else missing)
        with pytest.raises(IsADirectoryError):
            TriMesh.load(folder if as_string else Path(folder))


@pytest.mark.parametrize("path", [None, 0, 1.5, b"mesh.obj", ["mesh.obj"], True])
def test_load_refuses_what_is_not_a_path(path):
    with pytest.raises(TypeError):
        TriMesh.load(path)


# ---------------------------------------------------------------------------- TriMesh(vertices, faces)
@st.composite
def mesh_arrays(draw):
    """Vertices and faces: an icosphere's, or small random arrays (NaN, inf, any index)."""
    source = draw(st.sampled_from(["icosphere(0)", "icosphere(1)", "random"]))
    if source != "random":
        mesh = ICO0 if source == "icosphere(0)" else ICO1
        return mesh.vertices, mesh.faces
    n_vertices, n_faces = draw(st.integers(0, 6)), draw(st.integers(0, 5))
    vertices = draw(hnp.arrays(np.float64, (n_vertices, 3), elements=some_floats))
    indices = st.one_of(st.integers(-1, n_vertices), st.integers(-2**63, 2**63 - 1))
    faces = draw(hnp.arrays(np.int64, (n_faces, 3), elements=indices))
    return torch.from_numpy(vertices), torch.from_numpy(faces)


MESH_OPTIONS = {
    "validate": st.sampled_from([True, False]),
    "dtype": st.sampled_from([None, torch.float32, torch.float64]),
    "device": st.sampled_from([None, "cpu", torch.device("cpu")]),
}
WRONG_MESH_OPTIONS = {
    "validate": st.sampled_from([None, "no", 1, 0.0]),
    "dtype": st.sampled_from([torch.float16, torch.int64, torch.complex128, "float64", np.float64, float, 1]),
    "device": st.sampled_from(["meta", "cuda:7", "junk", "cpu:1", -1, 1.5, [1]]),
}


@st.composite
def mesh_calls(draw):
    wrong = draw(wrong_arguments(["vertices", "faces", "options"]))
    vertices, faces = draw(mesh_arrays())
    return {
        "vertices": draw(variants(vertices)) if "vertices" in wrong else vertices,
        "faces": draw(variants(faces)) if "faces" in wrong else faces,
        **draw(options(WRONG_MESH_OPTIONS if "options" in wrong else MESH_OPTIONS)),
    }


# the meta device: a RuntimeError (Tensor.item() cannot be called on meta tensors)
@example(call={"vertices": ICO0.vertices, "faces": ICO0.faces, "device": "meta"})
# sparse vertices: RuntimeError (COO: unsupported memory format option Contiguous; CSR: torch.empty:
# Only batched sparse compressed (non-block) tensors are supported)
@example(call={"vertices": ICO0.vertices.to_sparse(), "faces": ICO0.faces})
@example(call={"vertices": ICO0.vertices.to_sparse_csr(), "faces": ICO0.faces})
# sparse faces: NotImplementedError (COO: aten::eq.Tensor on SparseCPU), RuntimeError (CSR: select(): no view)
@example(call={"vertices": ICO0.vertices, "faces": ICO0.faces.to_sparse()})
@example(call={"vertices": ICO0.vertices, "faces": ICO0.faces.to_sparse_csr()})
@given(call=mesh_calls())
def test_trimesh_returns_a_mesh_or_raises_a_documented_error(call):
    mesh = outcome(lambda: TriMesh(**call), ARGUMENT_ERRORS)
    # validate=False takes the arrays as they are, by design.
    if mesh is not None and call.get("validate", True):
        assert mesh.vertices.dtype in (torch.float32, torch.float64) and mesh.faces.dtype == torch.long
        assert mesh.vertices.shape == (mesh.n_vertices, 3) and mesh.faces.shape == (mesh.n_faces, 3)
        assert bool(torch.isfinite(mesh.vertices).all())
        assert 0 <= int(mesh.faces.min()) and int(mesh.faces.max()) < mesh.n_vertices


# ---------------------------------------------------------------------------- time grids
CONTAINERS = {
    "list": list,
    "tuple": tuple,
    "float64 tensor": lambda values: torch.tensor(values, dtype=torch.float64),
    "numpy": lambda values: np.array(values, dtype=np.float64),
}
WRONG_CONTAINERS = {
    "float32 tensor": lambda values: torch.tensor(values, dtype=torch.float32),
    "int64 tensor": lambda values: torch.tensor(values, dtype=torch.float64).long(),
    "complex tensor": lambda values: torch.tensor(values, dtype=torch.complex128),
    "bool tensor": lambda values: torch.tensor(values, dtype=torch.float64).bool(),
    "nested list": lambda values: [values],
    "numpy scalars": lambda values: [np.float64(x) for x in values],
    "tensor scalars": lambda values: [torch.tensor(x, dtype=torch.float64) for x in values],
    "2-D numpy": lambda values: np.array(values, dtype=np.float64)[None],
    "string": lambda values: " ".join(map(str, values)),
}


@st.composite
def time_grids(draw, wrong=False, longest=3.0):
    """A strictly monotone grid of times in [-longest, longest] as a list, tuple, tensor or array; if
    ``wrong``, any floats (NaN, inf, 1e308, repeated, unsorted, none) in any container, or junk."""
    if not wrong:
        values = sorted(draw(st.lists(st.floats(-longest, longest), min_size=1, max_size=6, unique=True)),
                        reverse=draw(st.booleans()))
        return CONTAINERS[draw(st.sampled_from(sorted(CONTAINERS)))](values)
    if draw(st.integers(0, 5)) == 0:
        return draw(junk)
    values = draw(st.lists(some_floats, max_size=6))
    containers = {**CONTAINERS, **WRONG_CONTAINERS}
    return containers[draw(st.sampled_from(sorted(containers)))](values)


# ---------------------------------------------------------------------------- flowlines(mesh, v, t, n, ...)
#: Flow times for the default count round(300 |t| / r_M): up to 160 samples for |t| <= 0.5.
moderate_times = st.one_of(st.floats(0.01, 0.5), st.floats(-0.5, -0.01))
#: Wrong ones: 0, NaN, inf, junk, and times whose default count no memory holds (which must be
#: refused before anything is allocated; t between 0.5 and 1e10 is a long but legitimate solve).
wrong_default_count_times = st.one_of(
    st.sampled_from([0, -0.0, 1e10, -1e10, 1e300, 1e308, -1e308, math.inf, math.nan, 5e-324, 10**309]), junk,
)
wrong_sample_counts = st.one_of(
    st.integers(-3, 1),
    st.sampled_from([10**12, 2**63, 10**30, 2.5, math.nan, math.inf, -math.inf, True, "3", torch.tensor(3)]),
)
FLOWLINE_OPTIONS = {
    "method": st.sampled_from(["krylov", "taylor", "ode", "dense"]),
    "tol": st.sampled_from([None, 1e-8, 1e-4]),
    "scheme": st.sampled_from(["auto", "thesis", "stable"]),
    "strict": st.booleans(),
    "project": st.booleans(),
    "escape_factor": st.sampled_from([1.0, 3.0]),
    "sample_dtype": st.sampled_from([None, torch.float32]),
}
WRONG_FLOWLINE_OPTIONS = {
    "method": st.sampled_from(["Krylov", "", None, 3]),
    "tol": st.sampled_from([0, -1, math.nan, math.inf, 1e-300, 1e300, True, "x", [1e-8]]),
    "scheme": st.sampled_from(["Stable", "", None]),
    "strict": st.sampled_from(["x", None]),
    "project": st.sampled_from(["x", None]),
    "escape_factor": st.sampled_from([0, -1, math.nan, math.inf, 1e308, "x", None]),
    "operator": st.sampled_from(["x", 5, CovariantDerivative.of(ICO1)]),
    "out": st.sampled_from([torch.empty(5, 12, 3, dtype=torch.int64), torch.empty(2, 12, 3, dtype=torch.float64),
                            torch.empty(5, 3, 12, dtype=torch.float64).transpose(1, 2), "x", np.empty((5, 12, 3))]),
    "sample_dtype": st.sampled_from([torch.float16, "float32", np.float32]),
    "m_max": st.sampled_from([0, -1, 10**12, 2.5, "x"]),
    "max_memory": st.sampled_from([0, 1, -1, math.nan, "x"]),
    "small": st.sampled_from(["x", None]),
    "bogus": st.just(1),
}


@st.composite
def flowline_calls(draw):
    """Keyword arguments of a flowlines call (mesh, v, t and n or times, options), one or two of them wrong."""
    wrong = draw(wrong_arguments(["mesh", "v", "t", "n", "times", "options"]))
    mesh = draw(st.sampled_from(NOT_MESHES if "mesh" in wrong else MESHES))
    call = {"mesh": mesh, "v": draw(face_fields(mesh if isinstance(mesh, TriMesh) else ICO0, "v" in wrong))}
    if "times" in wrong or ("t" not in wrong and "n" not in wrong and draw(st.booleans())):
        call["times"] = draw(time_grids("times" in wrong))
        if "t" in wrong:
            call["t"] = draw(moderate_times)  # times and t together
    else:
        n = draw(wrong_sample_counts if "n" in wrong else st.sampled_from([None, 2, 3, 5, 12]))
        if n is None:
            t = draw(wrong_default_count_times if "t" in wrong else moderate_times)
        else:
            t = draw(st.one_of(some_floats, junk) if "t" in wrong else st.floats(-3, 3).filter(bool))
        call.update(t=t, n=n)
    call.update(draw(options(WRONG_FLOWLINE_OPTIONS if "options" in wrong else FLOWLINE_OPTIONS)))
    return call


# a mesh that is not a TriMesh: AttributeError ('NoneType' object has no attribute 'n_vertices',
# 'str' object has no attribute 'dtype')
@example(call={"mesh": None, "v": ICO0_FIELD, "t": 0.3, "n": 5})
@example(call={"mesh": "icosphere", "v": ICO0_FIELD, "times": [0.0, 0.1]})
# a sparse field: NotImplementedError (COO: aten::as_strided on SparseCPU), RuntimeError (CSR: no strides)
@example(call={"mesh": ICO0, "v": ICO0_FIELD.to_sparse(), "t": 0.3, "n": 5})
@example(call={"mesh": ICO0, "v": ICO0_FIELD.to_sparse_csr(), "t": 0.3, "n": 5})
# n = inf: OverflowError (cannot convert float infinity to integer)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "t": 0.3, "n": math.inf})
# t = 1e308 with the default n: OverflowError in round(300 |t| / r_M)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "t": 1e308})
# an integer t beyond the float range: OverflowError (int too large to convert to float)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "t": 10**309, "n": 2})
# t = 1e308 with n given: the dense exponential's squarings overflowed (OverflowError 34)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "t": 1e308, "n": 2})
# ... and on a float32 mesh: RuntimeError (value cannot be converted to type float without overflow)
@example(call={"mesh": ICO1, "v": tangent_field(ICO1), "t": 1e308, "n": 2})
# a long time with the Taylor method: one product per unit of t·|A|, unbounded (Hang)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "t": 1e10, "n": 2, "method": "taylor"})
@given(call=flowline_calls())
def test_flowlines_return_or_raise_a_documented_error(call):
    result = solve_outcome(lambda: tf.flowlines(**call), call)
    if result is not None:
        assert isinstance(result, Flowlines)
        assert result.points.shape == (len(result.times), call["mesh"].n_vertices, 3)


# ---------------------------------------------------------------------------- expm_multiply(A, B, t, ...)
class MatrixFree:
    """A linear operator known by its shape, dtype, device and products (a real one's products of a
    complex block are the library's to split)."""

    def __init__(self, matrix, shape=None):
        self.matrix = matrix
        self.shape = tuple(matrix.shape) if shape is None else shape
        self.dtype, self.device = matrix.dtype, matrix.device

    def matmul(self, X):
        return self.matrix @ X

    def __repr__(self):
        return f"MatrixFree(shape={self.shape})"


OPERATOR_FORMS = {
    "as it is": lambda A: A,
    "dense": lambda A: A.to_dense(),
    "COO": lambda A: A.to_sparse_coo(),
    "matrix-free": lambda A: MatrixFree(A.to_dense()),
}
WRONG_OPERATOR_FORMS = {
    "CSC": lambda A: A.to_dense().to_sparse_csc(),
    "BSR": lambda A: A.to_dense().to_sparse_bsr((1, 1)),
    "matrix-free, 1-D shape": lambda A: MatrixFree(A.to_dense(), shape=(A.shape[0],)),
    "matrix-free, shape of strings": lambda A: MatrixFree(A.to_dense(), shape=("n", "n")),
    "numpy": lambda A: _to_numpy(A),
}


@st.composite
def operators(draw, n, wrong=False):
    """A: the flow's sparse derivation (n = 12) or a random dense matrix, as a tensor or an operator."""
    if n == ICO0.n_vertices and draw(st.booleans()):
        A = ICO0_OPERATOR
    else:
        entries = some_floats if wrong else st.floats(-2, 2)
        A = torch.from_numpy(draw(hnp.arrays(np.float64, (n, n), elements=entries)))
    if not wrong:
        return OPERATOR_FORMS[draw(st.sampled_from(sorted(OPERATOR_FORMS)))](A)
    form = draw(st.sampled_from(["changed"] + sorted(WRONG_OPERATOR_FORMS)))
    return draw(variants(A.to_dense())) if form == "changed" else WRONG_OPERATOR_FORMS[form](A)


@st.composite
def blocks(draw, n, wrong=False):
    """B: the mesh's vertices (n = 12) or a random (n,), (n, 1) or (n, 3) block; :func:`variants` if ``wrong``."""
    if n == ICO0.n_vertices and draw(st.booleans()):
        B = ICO0.vertices
    else:
        shape = draw(st.sampled_from([(n,), (n, 1), (n, 3)]))
        B = torch.from_numpy(draw(hnp.arrays(np.float64, shape, elements=st.floats(-2, 2))))
    return draw(variants(B)) if wrong else B


EXPM_OPTIONS = {
    "method": st.sampled_from(["krylov", "taylor", "ode", "dense"]),
    "tol": st.sampled_from([None, 1e-8, 1e-4]),
    "adjoint": st.sampled_from(["auto", "chebyshev", "solver"]),
    "structure": st.sampled_from(["auto", "general"]),
    "return_info": st.booleans(),
}
WRONG_EXPM_OPTIONS = {
    "method": st.sampled_from(["x", "", None, 1]),
    "tol": st.sampled_from([0, -1, math.nan, math.inf, 1e-300, 1e300, True, "x", [1e-8]]),
    "adjoint": st.sampled_from(["x", None]),
    "structure": st.sampled_from(["x", "skew-hermitian", None]),
    "return_info": st.sampled_from(["x", None]),
    "out": st.sampled_from([torch.empty(2, 12, 3), torch.empty(12, 3, dtype=torch.float16),
                            torch.empty(12, 3, dtype=torch.int64), torch.empty(3, 12, dtype=torch.float64).t(), "x",
                            np.empty((12, 3))]),
    "m_max": st.sampled_from([1, 0, -1, 10**12, 2.5, True, "x", None]),
    "max_memory": st.sampled_from([0, 1, -1, math.nan, math.inf, "x"]),
    "orth": st.sampled_from(["full", "incomplete", "x"]),
    "orth_window": st.sampled_from([1, 0, -1, 10**12, "x"]),
    "check_every": st.sampled_from([1, 0, -1, 10**12, "x"]),
    "small": st.sampled_from(["krylov", "x", None]),
    "max_degree": st.sampled_from([1, 0, -1, 10**9, "x"]),
    "ode_method": st.sampled_from(["rk4", "euler", "x"]),
    "rtol": st.sampled_from([0, -1, math.nan]),
    "atol": st.sampled_from([0, -1, math.nan]),
    "max_size": st.sampled_from([0, -1, "x"]),
    "bogus": st.just(1),
}
#: Valid times: |t A| stays below about 10, where every method takes well under the deadline.
scalar_times = st.floats(-1, 1) | st.integers(-1, 1)
wrong_scalar_times = st.sampled_from(NASTY_FLOATS[5:] + (10**309, True, 1j, "0.5", np.array(0.5)))


@st.composite
def expm_calls(draw):
    """Keyword arguments of an expm_multiply call (A, B, t, options), one or two of them wrong."""
    wrong = draw(wrong_arguments(["A", "B", "t", "options"]))
    n = draw(st.sampled_from([ICO0.n_vertices, 3, 1, 0] if wrong & {"A", "B"} else [ICO0.n_vertices, 3, 1]))
    if "t" in wrong:
        t = draw(st.one_of(wrong_scalar_times, time_grids(wrong=True)))
    else:
        t = draw(st.one_of(scalar_times, time_grids(longest=1.0)))
    call = {"A": draw(operators(n, "A" in wrong)), "B": draw(blocks(n, "B" in wrong)), "t": t}
    call.update(draw(options(WRONG_EXPM_OPTIONS if "options" in wrong else EXPM_OPTIONS)))
    return call


EYE2 = torch.eye(2, dtype=torch.float64)
ROTATION = torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=torch.float64)
ONES2 = torch.ones(2, dtype=torch.float64)


# huge times, the dense exponential: A / 2.0**squarings overflows (OverflowError 34)
@example(call={"A": EYE2, "B": ONES2, "t": 1e308})
@example(call={"A": ROTATION, "B": ONES2, "t": 1e308, "method": "dense"})
# huge times, Taylor: OverflowError (cannot convert float infinity to integer)
@example(call={"A": EYE2, "B": ONES2, "t": 1e300, "method": "taylor"})
@example(call={"A": ROTATION, "B": ONES2, "t": 1e308, "method": "taylor"})
# long times, Taylor: one product per unit of t·|A|, unbounded (Hang)
@example(call={"A": EYE2, "B": ONES2, "t": 1e10, "method": "taylor"})
@example(call={"A": 1e10 * EYE2, "B": ONES2, "t": 1.0, "method": "taylor"})
@example(call={"A": ROTATION, "B": ONES2, "t": 1e30, "method": "taylor"})
# long times, ODE: the explicit integrator's steps stay O(1) on a decaying flow (Hang) ...
@example(call={"A": -EYE2, "B": ONES2, "t": 1e6, "method": "ode"})
# ... and at extreme ones its step underflows: RuntimeError (torchdiffeq dopri5 failed, underflow in dt)
@example(call={"A": -EYE2, "B": ONES2, "t": 1e200, "method": "ode"})
# an integer time beyond the float range: OverflowError (int too large to convert to float)
@example(call={"A": EYE2, "B": ONES2, "t": 10**309})
# a sparse A that is not 2-D: RuntimeError (coo_to_sparse_csr ... sparse_dim()!=2 is not supported)
@example(call={"A": ONES2.to_sparse(), "B": ONES2, "t": 0.0})
@given(call=expm_calls())
def test_expm_multiply_returns_or_raises_a_documented_error(call):
    result = solve_outcome(lambda: tf.expm_multiply(**call), call)
    if result is not None:
        X = result[0] if call.get("return_info") else result
        assert isinstance(X, torch.Tensor)


# ---------------------------------------------------------------------------- trace(mesh, v, seeds, ...)
@st.composite
def barycentric(draw, count):
    """(count, 3) positive coordinates summing to 1."""
    weights = draw(hnp.arrays(np.float64, (count, 3), elements=st.floats(0.01, 1)))
    return weights / weights.sum(1, keepdims=True)


@st.composite
def seeds(draw, mesh, wrong=False):
    """Vertex ids, a vertex mask or points (face ids, barycentric coordinates) on ``mesh``; if
    ``wrong``, out-of-range or non-integer ids, masks of the wrong length, coordinates that are
    negative, NaN or do not sum to 1, tensors changed by :func:`variants`, or junk."""
    kind = draw(st.sampled_from(["vertices", "mask", "points"] + ["junk"] * wrong))
    if kind == "junk":
        return draw(junk)
    if kind == "mask":
        length = draw(st.sampled_from([mesh.n_vertices, 1, 0] if wrong else [mesh.n_vertices]))
        mask = torch.from_numpy(draw(hnp.arrays(np.bool_, length)))
        return draw(variants(mask)) if wrong else mask
    if kind == "vertices":
        ids = st.integers(0, mesh.n_vertices - 1)
        if wrong:
            ids = st.one_of(ids, st.integers(-2, mesh.n_vertices + 1), st.sampled_from(NASTY_INTS))
        values = draw(st.lists(ids, max_size=4))
        if any(abs(i) >= 2**63 for i in values) or draw(st.booleans()):
            return values
        return draw(variants(torch.tensor(values))) if wrong else torch.tensor(values)
    count = draw(st.integers(0, 3))
    face_ids = st.integers(0, mesh.n_faces - 1)
    if wrong:
        face_ids = st.one_of(face_ids, st.sampled_from(NASTY_INTS[3:10]))
    faces = draw(st.lists(face_ids, min_size=count, max_size=count))
    bary = draw(barycentric(count))
    if wrong and draw(st.booleans()):
        bary = draw(hnp.arrays(np.float64, (count, draw(st.sampled_from([3, 2, 4]))), elements=some_floats))
    if any(abs(f) >= 2**63 for f in faces):
        return faces, bary.tolist()
    if wrong:
        return draw(variants(torch.tensor(faces))), draw(variants(torch.from_numpy(bary)))
    return torch.tensor(faces, dtype=torch.long), torch.from_numpy(bary).to(mesh.dtype)


LIMITS = {"max_length": st.sampled_from([None, 0, 0.5, 2.0]), "max_time": st.sampled_from([None, 0, 0.5, 2.0]),
          "max_steps": st.sampled_from([None, 1, 5, 50])}
wrong_limits = st.sampled_from([-1, math.nan, math.inf, 1e308, 5e-324, 10**309, True, "1", "x", torch.tensor(1.0),
                                [1.0], 1j])
WRONG_LIMITS = {"max_length": wrong_limits, "max_time": wrong_limits,
                "max_steps": st.sampled_from([0, -1, 2.5, True, "3", np.int64(3), 2**31, 2**63, 10**30])}


@st.composite
def trace_calls(draw):
    """Keyword arguments of a trace call (mesh, v, seeds, limits, direction), one or two of them wrong."""
    wrong = draw(wrong_arguments(["mesh", "v", "seeds", "limits", "direction"]))
    mesh = draw(st.sampled_from(NOT_MESHES if "mesh" in wrong else MESHES))
    target = mesh if isinstance(mesh, TriMesh) else ICO0
    directions = ["Forward", "", None, 1] if "direction" in wrong else ["forward", "backward"]
    call = {"mesh": mesh, "v": draw(face_fields(target, "v" in wrong)), "seeds": draw(seeds(target, "seeds" in wrong)),
            "direction": draw(st.sampled_from(directions))}
    call.update(draw(options(WRONG_LIMITS if "limits" in wrong else LIMITS)))
    if isinstance(call.get("max_steps"), int) and call["max_steps"] > 10**4:
        # Billions of steps along a closed orbit are asked for, not a hang: bound the path by its length.
        call["max_length"] = 1.0
    return call


# a sparse field: NotImplementedError (COO: aten::ne.Scalar on SparseCPU), RuntimeError (CSR: unsupported
# tensor layout)
@example(call={"mesh": ICO0, "v": ICO0_FIELD.to_sparse(), "seeds": [0]})
@example(call={"mesh": ICO0, "v": ICO0_FIELD.to_sparse_csr(), "seeds": [0]})
# sparse seeds: RuntimeError (vertex ids: reshape is not implemented for sparse tensors),
# NotImplementedError (face ids: aten::lt.Scalar on SparseCPU)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "seeds": torch.tensor([0]).to_sparse()})
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "seeds": (torch.tensor([0]).to_sparse(), torch.tensor([[1.0, 0, 0]]))})
# max_steps beyond int64: OverflowError (int too big to convert)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "seeds": [0], "max_steps": 10**30, "max_length": 1.0})
# an integer limit beyond the float range: OverflowError (int too large to convert to float)
@example(call={"mesh": ICO0, "v": ICO0_FIELD, "seeds": [0], "max_length": 10**309})
@given(call=trace_calls())
def test_trace_returns_or_raises_a_documented_error(call):
    result = outcome(lambda: tf.trace(**call), TRACE_ERRORS)
    if result is not None:
        assert isinstance(result, TraceResult)
        assert result.points.shape[0] == result.counts.shape[0] and result.points.shape[2] == 3


# ---------------------------------------------------------------------------- Flowlines.save(path)
_FLOWLINES = []


def saved_flowlines():
    """Three samples of the flowlines of a tangent field on icosphere(0), computed once."""
    if not _FLOWLINES:
        _FLOWLINES.append(tf.flowlines(ICO0, ICO0_FIELD, 0.3, 3))
    return _FLOWLINES[0]


def assert_complete(path, flowlines):
    """The file at ``path`` holds every sample of ``flowlines`` in its format."""
    n, count, _ = flowlines.points.shape
    suffix = path.suffix.lower()
    if suffix == ".npz":
        with np.load(path) as saved:
            np.testing.assert_array_equal(saved["points"], flowlines.points.numpy())
        return
    text = path.read_text(encoding="ascii")
    lines = text.splitlines()
    if suffix == ".obj":
        assert sum(line.startswith("v ") for line in lines) == n * count
        assert sum(line.startswith("l ") for line in lines) == count
    elif suffix == ".ply":
        header = lines[: lines.index("end_header") + 1]
        assert f"element vertex {n * count}" in header and f"element edge {count * (n - 1)}" in header
        assert len(lines) == len(header) + n * count + count * (n - 1)
    else:
        assert f"POINTS {n * count} double" in lines and f"LINES {count} {count * (n + 1)}" in lines
        assert len(lines) - lines.index("LOOKUP_TABLE default") - 1 == n * count


def _possible_name(folder, name):
    """Whether the OS can hold a file of this name in ``folder`` (whatever the library writes)."""
    if name in ("", ".", "..") or "\x00" in name:
        return False
    try:
        encoded = os.fsencode(name)
    except UnicodeEncodeError:
        return False
    return len(encoded) <= os.pathconf(folder, "PC_NAME_MAX")


file_names = st.one_of(
    names,
    st.sampled_from(["", ".", "..", "flowlines", ".hidden", "a.part", "a.npz", "a b", "é", "-rf", "x\x00y"]),
    st.builds(lambda character, count: character * count, st.sampled_from("xé"), st.integers(100, 260)),
)
save_suffixes = st.one_of(
    st.sampled_from([".npz", ".NPZ", ".Npz", ".ply", ".Ply", ".PLY", ".obj", ".OBJ", ".vtk", ".VTK"]),
    st.sampled_from(["", ".", ".txt", ".npy", ".npzx", ".tar.npz", ".npz.part", ".ply~"]),
    st.text(max_size=5).map(lambda text: "." + text.replace("/", "").replace("\x00", "")),
)
SENTINEL = b"the file as it was before the save\n"


def _listing(folder):
    """{name: bytes, or None for a folder} of everything in ``folder``, hidden files included."""
    return {entry.name: None if entry.is_dir() else Path(entry.path).read_bytes() for entry in os.scandir(folder)}


# a name of 240 characters that the OS holds, but whose temporary name (16 longer) it does not:
# OSError (File name too long)
@example(name="x" * 240, suffix=".npz", compress=True, before="nothing", as_string=False)
@example(name="x" * 240, suffix=".ply", compress=True, before="a file", as_string=False)
@given(name=file_names, suffix=save_suffixes, compress=st.sampled_from([True, False, None, "x", 0]),
       before=st.sampled_from(["nothing", "a file", "a folder", "no parent folder"]), as_string=st.booleans())
def test_save_leaves_the_complete_file_or_the_folder_as_it_was(name, suffix, compress, before, as_string):
    flowlines = saved_flowlines()
    with tempfile.TemporaryDirectory() as folder:
        filename = name + suffix
        possible = _possible_name(folder, filename)
        parent = Path(folder) / "missing" if before == "no parent folder" else Path(folder)
        path = parent / filename
        # The OS itself refuses names it cannot hold: OSError (name too long) is then the answer.
        documented = ARGUMENT_ERRORS + (() if possible else (OSError,))
        if before == "no parent folder":
            documented += (FileNotFoundError,)
        elif before == "a folder" and possible:
            path.mkdir()
            documented += (IsADirectoryError,)
        elif before == "a file" and possible:
            path.write_bytes(SENTINEL)
        was = _listing(folder)
        saved = outcome(lambda: flowlines.save(str(path) if as_string else path, compress=compress), documented)
        if saved is None:
            assert _listing(folder) == was
        else:
            left = sorted(os.listdir(folder))
            assert left == [filename], f"a save to {filename!r} left {left}"
            assert_complete(path, flowlines)
