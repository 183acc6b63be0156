"""Time and memory of one training step on batches of meshes: forward and backward through the flow.

Problem: a pool of meshes, each scaled to r_M = 1 (``--pool large``, the default: four
of 10242–40000 vertices, icosphere(5), a 128 × 160 torus, a 173 × 173 grid, a 200 × 200
torus; ``medium``: three of about 2600; ``small``: 162 and 128); a batch of B meshes
takes them in turn (B = 16 of the large pool: each four times). One step, as in
examples/train_on_meshes.py: an ``MLPField`` (hidden 32, 32; normalized fields) predicts
every mesh's field, ``Flow(t=0.1, n=30)`` (0.1 r_M, the thesis's 300 samples per r_M)
transports the positions, the loss is the mean over the batch of the mean squared
distance to fixed random targets, then ``loss.backward()``. Both batch modes of
:func:`torchflow.nn.functional.flow`: ``loop`` (one solve per mesh) and ``block`` (one
block-diagonal solve for the batch).

Measurement: every (dtype, B, mode) runs in a fresh subprocess with ``--threads`` torch
threads (default 1: on a shared 2-core machine a second thread made a small training run
15× slower). Time: the median over ``--repeats`` steps after one untimed step, forward
(MLP, D_v, solve, loss) and backward separately. Memory: the resident set size during
the untimed step above its value just before (sampled every millisecond, as in
bench_autograd); on CUDA, ``torch.cuda.max_memory_allocated`` above the start.

Usage::

    python benchmarks/bench_training.py [--batches 1 4 16] [--dtypes float32 float64]
                                        [--pool large|medium|small] [--repeats 3] [--threads 1]
                                        [--tol TOL] [--quick] [--out FILE.md]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_autograd import _PeakMemory  # noqa: E402

FLOW_TIME, N_TIMES = 0.1, 30
DTYPES = {"float32": torch.float32, "float64": torch.float64}


def mesh_pool(pool, dtype, device):
    """The meshes a batch cycles through: ``small`` (162 and 128 vertices), ``medium`` (~2.6k), ``large`` (10k–40k)."""
    from torchflow import meshes

    if pool == "small":
        made = [meshes.icosphere(2), meshes.torus(major_sections=16, minor_sections=8)]
    elif pool == "medium":
        made = [meshes.icosphere(4), meshes.torus(major_sections=64, minor_sections=40), meshes.grid(50, 50)]
    else:
        made = [
            meshes.icosphere(5),
            meshes.torus(major_sections=160, minor_sections=128),
            meshes.grid(173, 173),
            meshes.torus(major_sections=200, minor_sections=200),
        ]
    # r_M = 1 for all, so one time grid (and one block system) serves the batch.
    return [m.with_vertices(m.vertices / m.characteristic_length).to(dtype=dtype, device=device) for m in made]


def worker(dtype_name, batch_size, mode, repeats, pool, device, tol=None):
    from torchflow.nn import Flow, MLPField

    dtype = DTYPES[dtype_name]
    made = mesh_pool(pool, dtype, device)
    batch = [made[i % len(made)] for i in range(batch_size)]
    generator = torch.Generator().manual_seed(0)
    targets = [(m.vertices + 0.01 * torch.randn(m.vertices.shape, generator=generator, dtype=dtype).to(device)) for m in batch]
    torch.manual_seed(0)
    network = MLPField(hidden=(32, 32), normalized=True, dtype=dtype).to(device)
    flow = Flow(t=FLOW_TIME, n=N_TIMES, batch=mode, tol=tol)

    def sync():
        if device != "cpu":
            torch.cuda.synchronize()

    def step():
        network.zero_grad()
        start = time.perf_counter()
        outs = flow(batch, network(batch))
        loss = sum(((out - target) ** 2).sum(-1).mean() for out, target in zip(outs, targets)) / len(batch)
        sync()
        middle = time.perf_counter()
        loss.backward()
        sync()
        return middle - start, time.perf_counter() - middle

    if device == "cpu":
        with _PeakMemory() as memory:
            step()
        extra = memory.extra
    else:
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
        step()
        extra = torch.cuda.max_memory_allocated() - base
    times = [step() for _ in range(repeats)]
    return {
        "dtype": dtype_name,
        "batch": batch_size,
        "mode": mode,
        "vertices": sum(m.n_vertices for m in batch),
        "forward": statistics.median(t[0] for t in times),
        "backward": statistics.median(t[1] for t in times),
        "memory": extra,
    }


def run_configuration(dtype_name, batch_size, mode, repeats, pool, device, threads, tol=None):
    command = [sys.executable, __file__, "--worker", dtype_name, str(batch_size), mode, str(repeats), pool, device,
               "default" if tol is None else repr(tol)]
    # The repository root first, so the worker imports this checkout's torchflow.
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    done = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"worker {dtype_name} B={batch_size} {mode} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def table(rows):
    """Markdown: one line per (dtype, B), loop and block side by side, block/loop ratios."""
    lines = [
        "| dtype | B | vertices | loop fwd s | loop bwd s | loop step s | loop MB | block fwd s | block bwd s | block step s | block MB | block/loop step |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keyed = {(r["dtype"], r["batch"], r["mode"]): r for r in rows}
    for dtype, batch in sorted({(r["dtype"], r["batch"]) for r in rows}, key=lambda k: (k[0], k[1])):
        loop, block = keyed.get((dtype, batch, "loop")), keyed.get((dtype, batch, "block"))
        cells = [dtype, str(batch), str((loop or block)["vertices"])]
        for r in (loop, block):
            if r is None:
                cells += ["–"] * 4
            else:
                cells += [f"{r['forward']:.3f}", f"{r['backward']:.3f}", f"{r['forward'] + r['backward']:.3f}", f"{r['memory'] / 2**20:.0f}"]
        ratio = "–" if loop is None or block is None else f"{(block['forward'] + block['backward']) / (loop['forward'] + loop['backward']):.2f}"
        lines.append("| " + " | ".join(cells + [ratio]) + " |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "float64"], choices=sorted(DTYPES))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (default 1, as bench_autograd)")
    parser.add_argument("--pool", choices=("small", "medium", "large"), default="large", help="mesh sizes (default large)")
    parser.add_argument("--quick", action="store_true", help="--pool small: a 162- and a 128-vertex mesh, seconds")
    parser.add_argument("--out", type=Path, help="also write the table to this markdown file")
    parser.add_argument("--tol", type=float, default=None,
                        help="the solves' tolerance for every dtype (default: each dtype's own, 1e-5 / 1e-8)")
    parser.add_argument("--worker", nargs=7, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        dtype_name, batch_size, mode, repeats, pool, device, tol = args.worker
        tol = None if tol == "default" else float(tol)
        print(json.dumps(worker(dtype_name, int(batch_size), mode, int(repeats), pool, device, tol)))
        return None
    pool = "small" if args.quick else args.pool
    from tqdm import tqdm

    configurations = [
        (dtype, batch, mode)
        for dtype in args.dtypes
        for batch in args.batches
        for mode in (("loop",) if batch == 1 else ("loop", "block"))
    ]
    rows = [
        run_configuration(dtype, batch, mode, args.repeats, pool, args.device, args.threads, args.tol)
        for dtype, batch, mode in tqdm(configurations, desc="configurations")
    ]
    text = table(rows)
    print(text)
    if args.out:
        partial = args.out.with_name(args.out.name + ".partial")
        partial.write_text(text + "\n")
        partial.replace(args.out)
    return rows


if __name__ == "__main__":
    main()
