"""Every stage of the flowline job, from arrays to a picture, against mesh size (issue 12).

Unit icospheres of |V| = 10242 … 2621442, v = normalized J grad(z + xy), t = 0.1 r_M, 30 samples,
float64. Each size runs in fresh processes (``--repeats`` of them; medians), so every first
call is a first call and the peak memory (max RSS) is that of the job alone. Stages, in order:

validate (``TriMesh(V, F)``), field (gradient, rotation, normalization), pattern (the D_v
pattern, ``CovariantDerivative(mesh)``), D_v (its values for the field), exponential (the
first ``expm_multiply`` on this mesh), escape check; their sum is the whole job from arrays.
Then a new field on the known mesh (``flowlines`` again, median of 3 calls), rendering (a PNG
of a subsample of the flowlines) and saving (``Flowlines.save`` to .npz). scipy's
``expm_multiply`` on the same D_v and grid runs alongside up to ``--scipy-max`` vertices.
Before each process a probe process fills 512 MiB of fresh memory, then the same memory
again, and times a 1024² matrix product (``host_probe``): on a host whose speed drifts, those
figures, in the table's last line and beside each process in ``bench_scale_runs.json``, say
which spell a row is from.

``--order``: the icosphere in its own hierarchical numbering (``subdivision``: each level's
midpoints after all older vertices, neighbours far apart in memory) and/or renumbered by
:func:`torchflow.spatially_ordered` before the job (``spatial``: a mesh that comes in spatial
order, as most scans do; the renumbering's own time is reported beside the job, not in it).
``--memory``: glibc's default allocator, which unmaps every freed block above 32 MiB, and/or
a process set by :func:`torchflow.process_memory.keep_freed_memory` (``kept``: freed memory
serves the next allocations, as in the ``torchflow`` program). Orders and allocators take
turns process by process; each process's page faults and system time over the whole job are
in the table and the JSON.

    python benchmarks/bench_scale.py                                   # all sizes, 3 repeats
    python benchmarks/bench_scale.py --sizes 10242 40962 --repeats 1   # quick
    python benchmarks/bench_scale.py --sizes 2621442 --order subdivision spatial --scipy-max 0
    python benchmarks/bench_scale.py --sizes 2621442 --memory default kept --scipy-max 0 --no-render --no-save
    python benchmarks/bench_scale.py --threads 1 --clock cpu           # on a machine others load too
    THP_MEM_ALLOC_ENABLE=1 python benchmarks/bench_scale.py            # torch's huge-page allocation, as the CLI
"""
import argparse
import functools
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from datetime import date
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO)]

LEVELS = {642: 3, 2562: 4, 10242: 5, 40962: 6, 163842: 7, 655362: 8, 2621442: 9}
DEFAULT_SIZES = [10242, 40962, 163842, 655362, 2621442]
STAGES = ["validate", "field", "pattern", "D_v", "exponential", "escape check"]
LATER = ["new field, known mesh", "rendering", "saving"]


def _peak_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def run_child(n_vertices, scipy_max, render, save, threads=None, clock="wall", order="subdivision", memory="default"):
    """One process, one size, one vertex order: every stage's time and the peak RSS after it (a JSON line).

    ``clock="cpu"`` times the process's CPU time instead of the wall clock: on a shared,
    overloaded machine (more runnable threads than cores) the wall clock mostly measures the
    waits for a core, the CPU time of a one-thread run the work done.
    """
    if memory == "kept":
        from torchflow.process_memory import keep_freed_memory

        if not keep_freed_memory():
            raise SystemExit("--memory kept needs Linux with glibc")
    import torch

    if threads:
        torch.set_num_threads(threads)
    now = time.process_time if clock == "cpu" else time.perf_counter

    from torchflow import CovariantDerivative, TriMesh, fields, flowlines, meshes, spatially_ordered
    from torchflow.expm import expm_multiply
    from torchflow.flow import escaped_flowlines

    generated = meshes.icosphere(LEVELS[n_vertices])
    renumbering = None
    if order == "spatial":
        start = now()
        generated = spatially_ordered(TriMesh(generated.vertices, generated.faces, validate=False), validate=False).mesh
        renumbering = now() - start
    V, F = generated.vertices.clone(), generated.faces.clone()
    del generated
    seconds, peak = {}, {}

    def stage(name, function):
        start = now()
        value = function()
        seconds[name] = now() - start
        peak[name] = _peak_gb()
        return value

    def field_of(mesh, f):
        return fields.normalize(mesh, fields.rotate(mesh, fields.gradient(mesh, f)))[0]

    usage_before = resource.getrusage(resource.RUSAGE_SELF)
    mesh = stage("validate", lambda: TriMesh(V, F))
    x, y, z = mesh.vertices.unbind(1)
    v = stage("field", lambda: field_of(mesh, z + x * y))
    t = 0.1 * mesh.characteristic_length
    times = torch.linspace(0, t, 30, dtype=mesh.dtype)
    build = stage("pattern", lambda: CovariantDerivative.of(mesh))
    D = stage("D_v", lambda: build(v))
    points, info = stage("exponential", lambda: expm_multiply(D, mesh.vertices, times, return_info=True))
    stage("escape check", functools.partial(escaped_flowlines, mesh, v, points, times))
    usage_after = resource.getrusage(resource.RUSAGE_SELF)
    del points
    other = field_of(mesh, z - 0.5 * x * y + 0.3 * y)
    again, lines = [], None
    for _ in range(3):
        lines = None  # one set of samples alive at a time, as in a user's loop
        start = now()
        lines = flowlines(mesh, other, t, 30)
        again.append(now() - start)
    seconds[LATER[0]] = statistics.median(again)
    peak[LATER[0]] = _peak_gb()
    with tempfile.TemporaryDirectory() as folder:
        if render:
            from torchflow.viz import render as draw

            stage("rendering", lambda: draw(mesh, lines, face_values=fields.norm(mesh, other), path=Path(folder) / "a.png"))
        if save:
            stage("saving", lambda: lines.save(Path(folder) / "a.npz"))
    scipy_seconds = None
    if n_vertices <= scipy_max:
        import scipy.sparse
        import scipy.sparse.linalg

        matrix = scipy.sparse.csr_matrix(
            (D.values().numpy(), D.col_indices().numpy(), D.crow_indices().numpy()), shape=D.shape
        )
        start = now()
        scipy.sparse.linalg.expm_multiply(matrix, mesh.vertices.numpy(), start=0.0, stop=t, num=30, endpoint=True)
        scipy_seconds = now() - start
    print(json.dumps({
        "n_vertices": n_vertices, "order": order, "memory": memory, "renumbering": renumbering, "seconds": seconds, "peak_gb": peak, "scipy": scipy_seconds,
        "products": info.matvecs, "steps": info.accepted_steps, "m_max": info.krylov_m_max,
        "m_max_reason": info.krylov_m_max_reason, "products_again": lines.info.matvecs,
        "basis_in_samples": info.basis_in_output,
        "page_faults": usage_after.ru_minflt - usage_before.ru_minflt,
        "system_seconds": usage_after.ru_stime - usage_before.ru_stime,
    }))


#: Bytes the host probe fills (see :func:`host_probe`).
PROBE_BYTES = 512 * 2**20


def host_probe():
    """Seconds to fill ``PROBE_BYTES`` of fresh memory, then the same memory again, and a matrix product: the host's state.

    Run in a process of its own before each child (``--probe``): in the parent, its torch and
    its 512 MiB would raise the children's peak RSS, which a child inherits from the process
    that starts it. On the VMs these tables come from, the cost of fresh memory (a page
    fault per page, which the host serves) drifts by a factor of several within an hour, and
    the processors' speed drifts too; both move every stage. The reused fill is the memory
    bandwidth. The three figures go beside each process's timings, so that rows from
    different spells can be told apart.
    """
    import torch

    start = time.perf_counter()
    block = torch.empty(PROBE_BYTES // 8, dtype=torch.float64)
    block.fill_(1.0)
    fresh = time.perf_counter() - start
    start = time.perf_counter()
    block.fill_(2.0)
    reused = time.perf_counter() - start
    del block
    # The processors' speed, which drifts too: a 1024² float64 matrix product (2.1 GFLOP).
    square = torch.rand(1024, 1024, dtype=torch.float64)
    products = []
    for _ in range(3):
        start = time.perf_counter()
        square @ square
        products.append(time.perf_counter() - start)
    return {"fresh_fill": fresh, "reused_fill": reused, "matmul": statistics.median(products)}


def _median_rows(runs):
    first = runs[0]
    row = {key: first[key] for key in ("n_vertices", "order", "memory", "products", "steps", "m_max", "m_max_reason", "products_again", "basis_in_samples")}
    renumberings = [run["renumbering"] for run in runs if run["renumbering"] is not None]
    row["renumbering"] = statistics.median(renumberings) if renumberings else None
    for key in ("seconds", "peak_gb"):
        row[key] = {stage: statistics.median(run[key][stage] for run in runs) for stage in first[key]}
    for key in ("page_faults", "system_seconds"):
        row[key] = statistics.median(run[key] for run in runs)
    scipy_runs = [run["scipy"] for run in runs if run["scipy"] is not None]
    row["scipy"] = statistics.median(scipy_runs) if scipy_runs else None
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=DEFAULT_SIZES, choices=sorted(LEVELS))
    parser.add_argument("--repeats", type=int, default=3, help="fresh processes per size (medians)")
    parser.add_argument("--scipy-max", type=int, default=655362, help="largest |V| to run scipy on")
    parser.add_argument("--no-render", action="store_true")
    parser.add_argument("--no-save", action="store_true")
    parser.add_argument("--order", nargs="+", choices=["subdivision", "spatial"], default=["subdivision"],
                        help="the icosphere's vertex numbering: its own, and/or renumbered in spatial order")
    parser.add_argument("--memory", nargs="+", choices=["default", "kept"], default=["default"],
                        help="glibc's default allocator and/or one that keeps freed memory (keep_freed_memory)")
    parser.add_argument("--threads", type=int, help="torch threads in each process (default: torch's)")
    parser.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                        help="time stages by the wall clock, or by the process's CPU time (for loaded machines)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "out")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.probe:
        print(json.dumps(host_probe()))
        return None
    if args.child:
        warnings.simplefilter("ignore")
        run_child(args.child, args.scipy_max, not args.no_render, not args.no_save, args.threads, args.clock, args.order[0],
                  args.memory[0])
        return None
    args.out.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()[0]
    rows, every_run = [], []
    for size in args.sizes:
        variants = [(order, memory) for order in args.order for memory in args.memory]
        runs = {variant: [] for variant in variants}
        # The variants take turns, repeat by repeat: on a host whose speed drifts, their
        # medians then come from the same minutes.
        for repeat in range(args.repeats):
            for order, memory in variants:
                command = [sys.executable, __file__, "--child", str(size), "--scipy-max", str(args.scipy_max),
                           "--order", order, "--memory", memory, "--clock", args.clock]
                command += ["--no-render"] * args.no_render + ["--no-save"] * args.no_save
                command += ["--threads", str(args.threads)] if args.threads else []
                probe = json.loads(subprocess.run([sys.executable, __file__, "--probe"], capture_output=True,
                                                  text=True, check=True).stdout)
                done = subprocess.run(command, capture_output=True, text=True, env=dict(os.environ))
                if done.returncode:
                    raise SystemExit(f"|V| = {size} ({order} order, {memory} memory) failed:\n{done.stderr}")
                runs[order, memory].append(dict(json.loads(done.stdout.strip().splitlines()[-1]), host_probe=probe))
                print(f"|V| = {size}, {order} order, {memory} memory, run {repeat + 1}/{args.repeats} done", file=sys.stderr)
        rows += [_median_rows(runs[variant]) for variant in variants]
        every_run += [run for variant in variants for run in runs[variant]]
    import torch

    from torchflow.viz.plots import plot_series

    stages = STAGES + [s for s in LATER if s in rows[0]["seconds"]]
    # The plot: one variant (the first asked for) against size.
    plotted = [row for row in rows if (row["order"], row["memory"]) == (args.order[0], args.memory[0])]
    sizes = [row["n_vertices"] for row in plotted]
    series = {stage: [row["seconds"][stage] for row in plotted] for stage in stages}
    series["scipy expm_multiply"] = [row["scipy"] if row["scipy"] is not None else float("nan") for row in plotted]
    png = args.out / "bench_scale.png"
    plot_series(sizes, series, png, ylabel="time (s)",
                title=f"flowline job by stage ({args.order[0]} order)\nJ grad(z + xy), t = 0.1 r_M, n = 30",
                figsize=(6.5, 4.5))
    header = ["|V|", "order", "freed memory", "renumbering (not in the job)"] + stages + ["whole job from arrays", "scipy expm_multiply", "scipy / whole job",
                                 "scipy / new field", "products (first, again)", "basis", "page faults, whole job (M)", "system time, whole job (s)",
                                 "peak RSS, whole job (GB)", "peak RSS, all stages (GB)"]
    lines = [
        f"{date.today()}, torch {torch.__version__}, {args.threads or torch.get_num_threads()} threads, {platform.machine()}, "
        f"float64, {args.clock} clock, THP_MEM_ALLOC_ENABLE={os.environ.get('THP_MEM_ALLOC_ENABLE', 'unset')}, "
        f"median of {args.repeats} fresh processes, load average "
        f"{load_before:.1f} before and {os.getloadavg()[0]:.1f} after; plot: {png.name}",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for row in rows:
        s = row["seconds"]
        whole = sum(s[stage] for stage in STAGES)
        scipy_time = row["scipy"]
        renumbering = f"{row['renumbering']:.3f}" if row["renumbering"] is not None else "—"
        freed = "kept" if row["memory"] == "kept" else "returned"
        cells = [str(row["n_vertices"]), row["order"], freed, renumbering] + [f"{s[stage]:.3f}" for stage in stages] + [f"{whole:.3f}"]
        cells += [f"{scipy_time:.2f}" if scipy_time else "—",
                  f"{scipy_time / whole:.1f}×" if scipy_time else "—",
                  f"{scipy_time / s[LATER[0]]:.1f}×" if scipy_time else "—",
                  f"{row['products']}, {row['products_again']}",
                  f"m ≤ {row['m_max']}, {row['steps']} step(s)" + (", in the samples" if row["basis_in_samples"] else ""),
                  f"{row['page_faults'] / 1e6:.2f}", f"{row['system_seconds']:.2f}",
                  f"{row['peak_gb']['escape check']:.2f}", f"{max(row['peak_gb'].values()):.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Basis size chosen: " + "; ".join(f"{row['n_vertices']} ({row['order']}, {row['memory']} memory): {row['m_max_reason']}"
                                              for row in rows)]
    fresh = [run["host_probe"]["fresh_fill"] for run in every_run]
    reused = [run["host_probe"]["reused_fill"] for run in every_run]
    matmul = [run["host_probe"]["matmul"] for run in every_run]
    lines += ["", f"Host probe before each process ({PROBE_BYTES >> 20} MiB filled by torch): fresh memory "
                  f"{min(fresh):.3f}–{max(fresh):.3f} s, the same memory again {min(reused):.3f}–{max(reused):.3f} s; "
                  f"a 1024² float64 matrix product {1e3 * min(matmul):.0f}–{1e3 * max(matmul):.0f} ms"]
    table = "\n".join(lines)
    (args.out / "bench_scale.md").write_text(table + "\n")
    # Every process's own figures, for the ranges behind the medians.
    (args.out / "bench_scale_runs.json").write_text(json.dumps(every_run, indent=1) + "\n")
    print(table)
    return rows


if __name__ == "__main__":
    main()
