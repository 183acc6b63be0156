"""DistributedDataParallel over meshes: two gloo processes on 127.0.0.1 average to the one-process gradient."""
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

import ddp_worker

WORKER = Path(__file__).with_name("ddp_worker.py")
TIMEOUT_S = 180


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(), reason="torch.distributed with gloo is not available")
def test_two_gloo_processes_average_to_the_single_process_gradient(tmp_path):
    port = free_port()
    # gloo binds to the loopback interface only; the repository root makes the worker import this torchflow.
    env = dict(os.environ, GLOO_SOCKET_IFNAME="lo", OMP_NUM_THREADS="1", PYTHONPATH=str(WORKER.parents[1]))
    outputs = [tmp_path / f"rank{rank}.pt" for rank in range(2)]
    workers = [
        subprocess.Popen(
            [sys.executable, str(WORKER), str(rank), "2", str(port), str(out)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for rank, out in enumerate(outputs)
    ]
    logs = []
    try:
        for worker in workers:
            logs.append(worker.communicate(timeout=TIMEOUT_S)[0])
    finally:
        for worker in workers:
            if worker.poll() is None:
                worker.kill()
                worker.wait()
    for rank, (worker, log) in enumerate(zip(workers, logs)):
        assert worker.returncode == 0, f"rank {rank} failed:\n{log}"
    rank0, rank1 = (torch.load(out) for out in outputs)

    meshes, targets = ddp_worker.dataset()
    single = ddp_worker.gradients(ddp_worker.model(), meshes, targets)
    assert len(single) == len(rank0) == len(rank1) > 0
    for g0, g1, g in zip(rank0, rank1, single):
        assert float(g.abs().max()) > 0
        torch.testing.assert_close(g0, g1, rtol=0, atol=0)
        # Same per-mesh solves; only the order of the all-reduce's sum differs.
        torch.testing.assert_close(g0, g, rtol=1e-10, atol=1e-14 * float(g.abs().max()))
