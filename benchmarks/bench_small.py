"""Per-call time of torchflow.expm_multiply on small dense problems, beside scipy's expm_multiply.

The issue-18 cases: A = inv(rand(n, n)) (scipy's test matrices, ‖A‖₁ up to ~10³) and
A = randn(n, n)/√n, real and complex, B (n, 3), t = 1 or 13 times on [0.1, 3.2], at
torchflow's default tol and at tol 1e-13 (the scipy-suite adapter's); scipy at its own
fixed double precision. Each cell: median over ``--repeats`` rounds of the mean of
``--calls`` calls; the ratio column is torchflow / scipy measured in the same round
order (interleaved), so machine noise hits both. Error: max |X − expm(tA)B| / max |expm(tA)B|.

    python benchmarks/bench_small.py [--sizes 7 20 40 100] [--threads 1] [--repeats 5] [--calls 20]
"""
import argparse
import datetime
import os
import statistics
import time

import numpy as np
import scipy.linalg
import scipy.sparse.linalg
import torch

import torchflow


def cases(n, rng):
    """(label, A as ndarray) pairs for size n."""
    inverse = scipy.linalg.inv(rng.random((n, n)))
    normal = rng.standard_normal((n, n)) / np.sqrt(n)
    complex_inverse = scipy.linalg.inv(rng.random((n, n)) + 1j * rng.random((n, n)))
    return [("inv(rand)", inverse), ("randn/√n", normal), ("complex inv(rand)", complex_inverse)]


def per_call(run, calls):
    start = time.perf_counter()
    for _ in range(calls):
        run()
    return (time.perf_counter() - start) / calls


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[7, 20, 40, 100])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--calls", type=int, default=20)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rng = np.random.default_rng(1234)
    print(f"date: {datetime.date.today()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch thread(s), "
          f"torch {torch.__version__}")
    print("| n | A | times | tol | torchflow ran | torchflow (ms) | scipy (ms) | ratio | error torchflow | error scipy |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in args.sizes:
        for label, A in cases(n, rng):
            B = (2 * rng.random((n, 3))).astype(A.dtype)
            A_torch, B_torch = torch.from_numpy(A), torch.from_numpy(B)
            for grid in ("t = 1", "13 times"):
                times = np.linspace(0.1, 3.2, 13) if grid == "13 times" else np.array([1.0])
                exact = np.stack([scipy.linalg.expm(t * A) @ B for t in times])
                scale = np.abs(exact).max()
                if grid == "t = 1":
                    def scipy_run():
                        return scipy.sparse.linalg.expm_multiply(A, B)[None]
                else:
                    def scipy_run():
                        return scipy.sparse.linalg.expm_multiply(A, B, start=0.1, stop=3.2, num=13, endpoint=True)
                t_torch = 1.0 if grid == "t = 1" else torch.from_numpy(times)
                for tol in (None, 1e-13):
                    def torch_run():
                        return torchflow.expm_multiply(A_torch, B_torch, t_torch, tol=tol, return_info=True)

                    mine, theirs = [], []
                    for _ in range(args.repeats):
                        mine.append(per_call(torch_run, args.calls))
                        theirs.append(per_call(scipy_run, args.calls))
                    result, info = torch_run()
                    result = result.numpy().reshape(exact.shape)
                    ratios = [a / b for a, b in zip(mine, theirs)]
                    ran = info.method + (f" (m = {max(info.krylov_sizes)}, {info.orthogonalization})"
                                         if info.krylov_sizes else "")
                    print(f"| {n} | {label} | {grid} | {tol or 'default'} | {ran} | "
                          f"{statistics.median(mine) * 1e3:.3f} | {statistics.median(theirs) * 1e3:.3f} | "
                          f"{statistics.median(ratios):.2f} | {np.abs(result - exact).max() / scale:.1e} | "
                          f"{np.abs(scipy_run() - exact).max() / scale:.1e} |", flush=True)


if __name__ == "__main__":
    main()
