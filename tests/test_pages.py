"""torchflow._pages: large CPU buffers on transparent huge pages where Linux offers them."""
import resource
import sys

import pytest
import torch

from torchflow import _pages


def _thp_mode():
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as mode:
            return mode.read()
    except OSError:
        return ""


def _thp_fallbacks():
    """The system's count of huge-page faults that fell back to small pages (0 where unknown)."""
    try:
        with open("/proc/vmstat") as stats:
            return sum(int(line.split()[1]) for line in stats if line.startswith("thp_fault_fallback "))
    except OSError:
        return 0


@pytest.mark.parametrize("shape", [(3,), (30, 1000, 3), (5, 700_000, 3)])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.complex128])
def test_empty_is_a_plain_writable_tensor_of_the_asked_shape(shape, dtype):
    buffer = _pages.empty(shape, dtype=dtype, device="cpu")
    assert buffer.shape == shape and buffer.dtype == dtype and buffer.is_contiguous()
    buffer.fill_(2)
    assert bool((buffer == 2).all())


@pytest.mark.skipif(not sys.platform.startswith("linux") or "[madvise]" not in _thp_mode(),
                    reason="needs Linux with transparent huge pages in madvise mode")
def test_a_large_buffer_takes_far_fewer_page_faults_than_4k_pages():
    size = 64 << 20
    fallbacks = _thp_fallbacks()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    buffer = _pages.empty(size // 8, dtype=torch.float64, device="cpu")
    buffer.fill_(1.0)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    if _thp_fallbacks() > fallbacks:
        pytest.skip("the kernel had no free huge page and fell back to 4 KiB pages")
    # 16384 faults on 4 KiB pages; on 2 MiB pages 32 plus the unaligned ends.
    assert faults < size // 4096 // 4, faults
