"""keep_freed_memory: a freed large tensor's pages serve the next one (checked in a process of its own)."""
import os
import platform
import subprocess
import sys
import textwrap

import pytest

from torchflow.process_memory import keep_freed_memory

_PROBE = textwrap.dedent("""
    import resource

    import torch

    from torchflow.process_memory import keep_freed_memory


    def faults_of_a_fresh_tensor():
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        torch.ones(2**24, dtype=torch.float64)  # 128 MiB, above glibc's largest mmap threshold; freed at once
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


    faults_of_a_fresh_tensor()
    returned = faults_of_a_fresh_tensor()
    kept = keep_freed_memory()
    faults_of_a_fresh_tensor()
    print(returned, int(kept), min(faults_of_a_fresh_tensor() for _ in range(3)))
""")


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="keep_freed_memory sets glibc's malloc")
def test_freed_memory_is_reused_after_the_call():
    # On torch's own huge-page allocation (THP_MEM_ALLOC_ENABLE) the blocks bypass this setting.
    environment = {name: value for name, value in os.environ.items() if name != "THP_MEM_ALLOC_ENABLE"}
    done = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, check=True, env=environment)
    returned, kept, after = map(int, done.stdout.split())
    assert kept == 1
    # By default every 128 MiB tensor is a new mapping (32768 faults on 4 KiB pages, 64 on huge
    # pages); kept, the next ones reuse the first one's memory (the least of three: a small
    # allocation of the interpreter's may split the freed block, and then the next one is new).
    assert returned >= 64
    assert after <= returned // 8


@pytest.mark.skipif(platform.libc_ver()[0] == "glibc", reason="on glibc the call changes the process")
def test_without_glibc_it_reports_that_nothing_changed():
    assert keep_freed_memory() is False
