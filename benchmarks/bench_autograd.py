"""Backward against forward: time and memory of gradients through exp(s D_v) X.

Problem: icospheres of 10242 … 163842 vertices, v = J grad f for the smooth
f = sin(3x) cos(2y) + z², normalized to area-weighted mean norm 1, the flowlines of the
positions X(t_i) = exp(t_i D_v) X at 30 times on [0, 0.2 r_M], loss Σ_i ⟨W_i, X(t_i)⟩
with fixed random W (or, for the ``loss at t_N`` rows, ⟨W_N, X(t_N)⟩ on the last output
alone); the gradient is taken with respect to v (|F| × 3), through D_v's construction.
Configurations:

* ``torchflow``: ``expm_multiply`` (krylov) with its default backward (``adjoint="auto"``:
  the Chebyshev adjoint for the loss on all outputs, the Krylov adjoint for the loss at
  t_N), tol 1e-8, and at tol 1e-11 (a higher Chebyshev degree: more memory);
* ``adjoint=solver``: the Krylov adjoint (one λ solve per nonzero output gradient) forced,
  at tol 1e-8 and at tol 1e-11, the reference of the gradient errors;
* ``odeint``: torchdiffeq dopri5 (rtol 1e-7, atol 1e-9), backpropagation through the solver;
* ``odeint_adjoint``: the same with torchdiffeq's adjoint method.

The torchdiffeq right-hand side is the segment sum (D_v X)_r = Σ_e vals_e X_{col_e} over
the rows of D_v's pattern, so its gradient stays on the pattern (torch's own sparse
product would return a dense |V| × |V| gradient).

Measurement: every configuration runs in a fresh subprocess with one torch thread. Times
are medians over ``--repeats`` runs (after one untimed run) of the forward (build D_v,
solve, loss) and of ``loss.backward()``. Memory: the resident set size, sampled every
millisecond from /proc/self/statm by a thread during the untimed run, above its value
just before the run (peak extra memory of forward + backward; torch frees large buffers
back to the system, so the sample follows the live tensors). Gradient error: relative to
the tol-1e-11 Krylov-adjoint gradient of the same size and loss.

Usage::

    python benchmarks/bench_autograd.py [--sizes 10242 40962 163842] [--ode-sizes 10242 40962]
                                        [--configurations ...] [--quick] [--repeats 3]
                                        [--out benchmarks/RESULTS_autograd.md]
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import torch

warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")

ICOSPHERE_SUBDIVISIONS = {642: 3, 2562: 4, 10242: 5, 40962: 6, 163842: 7}
N_TIMES = 30
FLOW_TIME = 0.2  # in units of r_M
CONFIGURATIONS = {
    "torchflow": {"tol": 1e-8},
    "torchflow tol=1e-11": {"tol": 1e-11},
    "torchflow, adjoint=solver": {"tol": 1e-8, "adjoint": "solver"},
    "torchflow tol=1e-11, adjoint=solver": {"tol": 1e-11, "adjoint": "solver"},
    "torchflow, loss at t_N": {"tol": 1e-8, "loss": "last"},
    "torchflow tol=1e-11, loss at t_N, adjoint=solver": {"tol": 1e-11, "loss": "last", "adjoint": "solver"},
    "odeint": {"adjoint": False},
    "odeint_adjoint": {"adjoint": True},
}
REFERENCES = {"all": "torchflow tol=1e-11, adjoint=solver", "last": "torchflow tol=1e-11, loss at t_N, adjoint=solver"}
ODE_RTOL, ODE_ATOL = 1e-7, 1e-9


class _PeakMemory:
    """Largest resident set size (bytes) seen by a sampling thread, while in the ``with`` block."""

    def __init__(self, interval=1e-3):
        self.interval = interval
        self.page = os.sysconf("SC_PAGE_SIZE")

    def _rss(self):
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * self.page

    def _sample(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self._rss())
            time.sleep(self.interval)

    def __enter__(self):
        self.start = self.peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())

    @property
    def extra(self):
        return self.peak - self.start


def _problem(n_vertices):
    from torchflow import fields, meshes

    mesh = meshes.icosphere(ICOSPHERE_SUBDIVISIONS[n_vertices])
    x, y, z = mesh.vertices.unbind(1)
    f = torch.sin(3 * x) * torch.cos(2 * y) + z**2
    v, _ = fields.normalize(mesh, fields.rotate(mesh, fields.gradient(mesh, f)))
    times = torch.linspace(0, FLOW_TIME * mesh.characteristic_length, N_TIMES, dtype=mesh.dtype)
    weights = torch.randn(N_TIMES, mesh.n_vertices, 3, generator=torch.Generator().manual_seed(0), dtype=mesh.dtype)
    return mesh, v, times, weights


class _SegmentSum(torch.nn.Module):
    """X ↦ D X for D given by its pattern (rows, cols) and values, differentiable on the pattern."""

    def __init__(self, rows, cols, values):
        super().__init__()
        self.rows, self.cols, self.values = rows, cols, values

    def forward(self, t, X):
        return X.new_zeros(X.shape).index_add_(0, self.rows, self.values[:, None] * X[self.cols])


def _solver(name, mesh):
    """f(D, X, times) -> (outputs (n_times, |V|, 3), ExpmInfo or None) for a configuration."""
    from torchdiffeq import odeint, odeint_adjoint

    from torchflow import expm_multiply
    from torchflow.sparse import csr_rows

    settings = CONFIGURATIONS[name]
    if "tol" in settings:
        def solve(D, X, times):
            adjoint = settings.get("adjoint", "auto")
            return expm_multiply(D, X, times, tol=settings["tol"], adjoint=adjoint, return_info=True)
        return solve

    def solve(D, X, times):
        rhs = _SegmentSum(csr_rows(D.crow_indices()), D.col_indices(), D.values())
        options = dict(rtol=ODE_RTOL, atol=ODE_ATOL, method="dopri5")
        if settings["adjoint"]:
            return odeint_adjoint(rhs, X, times, adjoint_params=(rhs.values,), **options), None
        return odeint(rhs, X, times, **options), None
    return solve


def worker(name, n_vertices, repeats, gradient_path):
    """Run one configuration; print a JSON line with the medians, memory and products."""
    from torchflow.operators import CovariantDerivative

    torch.set_num_threads(1)
    mesh, v0, times, weights = _problem(n_vertices)
    build = CovariantDerivative(mesh)
    solve = _solver(name, mesh)

    last_only = CONFIGURATIONS[name].get("loss") == "last"

    def run():
        v = v0.clone().requires_grad_()
        start = time.perf_counter()
        Y, info = solve(build(v, check=False), mesh.vertices, times)
        loss = (weights[-1] * Y[-1]).sum() if last_only else (weights * Y).sum()
        middle = time.perf_counter()
        loss.backward()
        return middle - start, time.perf_counter() - middle, v.grad, info

    with _PeakMemory() as memory:
        _, _, gradient, info = run()
    torch.save(gradient, gradient_path)
    timings = [run()[:2] for _ in range(repeats)]
    forward = statistics.median(t[0] for t in timings)
    backward = statistics.median(t[1] for t in timings)
    matvecs, adjoint = (None, "—") if info is None else (info.matvecs, info.adjoint)
    print(json.dumps({"forward": forward, "backward": backward, "memory": memory.extra, "matvecs": matvecs,
                      "adjoint": adjoint}))


def _loss(name):
    """"all" or "last": which loss a configuration differentiates."""
    return CONFIGURATIONS[name].get("loss", "all")


def _run_configuration(name, n_vertices, repeats, gradient_path):
    command = [sys.executable, __file__, "--worker", name, str(n_vertices), str(repeats), str(gradient_path)]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode:
        raise RuntimeError(f"{name} at {n_vertices} vertices failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=[10242, 40962, 163842], choices=sorted(ICOSPHERE_SUBDIVISIONS)
    )
    parser.add_argument("--configurations", nargs="+", default=list(CONFIGURATIONS), choices=list(CONFIGURATIONS))
    parser.add_argument("--ode-sizes", type=int, nargs="+", default=[642, 10242, 40962],
                        help="sizes at which the torchdiffeq configurations run (minutes and GBs per run beyond)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="642 vertices, one repeat: a smoke run")
    parser.add_argument("--out", type=Path, default=None, help="write the markdown table there")
    args = parser.parse_args(argv)
    sizes, repeats = ([642], 1) if args.quick else (args.sizes, args.repeats)
    wanted = set(args.configurations)
    # Each loss's reference runs first when any configuration with that loss is asked for.
    references = [r for loss, r in REFERENCES.items() if any(_loss(c) == loss for c in wanted)]
    configurations = references + [c for c in CONFIGURATIONS if c in wanted and c not in references]

    header = (
        "| vertices | configuration | backward ran | forward (s) | backward (s) | backward / forward "
        "| peak extra memory (MB) | forward products | gradient error |\n|---|---|---|---|---|---|---|---|---|"
    )
    rows = []
    print(header, flush=True)
    with tempfile.TemporaryDirectory() as scratch:
        for n_vertices in sizes:
            gradients = {}
            for name in configurations:
                if "tol" not in CONFIGURATIONS[name] and n_vertices not in args.ode_sizes:
                    continue
                path = Path(scratch) / f"{n_vertices}-{name.replace(' ', '_')}.pt"
                result = _run_configuration(name, n_vertices, repeats, path)
                gradients[name] = torch.load(path)
                reference_name = REFERENCES[_loss(name)]
                reference = gradients[reference_name]
                error = float((gradients[name] - reference).norm() / reference.norm())
                products = "—" if result["matvecs"] is None else str(result["matvecs"])
                row = (
                    f"| {n_vertices} | {name} | {result['adjoint']} | {result['forward']:.3f} | {result['backward']:.3f} | "
                    f"{result['backward'] / result['forward']:.1f} | {result['memory'] / 2**20:.0f} | {products} | "
                    f"{'(reference)' if name == reference_name else f'{error:.1e}'} |"
                )
                rows.append(row)
                print(row, flush=True)
    if args.out is not None:
        command = "python benchmarks/bench_autograd.py " + " ".join(argv if argv is not None else sys.argv[1:])
        args.out.write_text(
            "# Gradients through expm_multiply: backward against forward\n\n"
            f"Command: `{command}`  \nDate: 2026-12-12  \nMachine: 2-core CPU, torch {torch.__version__}, one torch "
            "thread per run, shared with other jobs (medians of the repeats).\n\n"
            + header + "\n" + "\n".join(rows) + "\n"
        )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--worker":
        worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5])
    else:
        main()
