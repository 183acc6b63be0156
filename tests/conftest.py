import pytest
import torch

from helpers import bumpy_sphere


@pytest.fixture(scope="module")
def single_thread():
    """One torch thread for a test module of tiny matrices: threads only add overhead there."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def bumpy():
    """An irregular closed mesh (randomly displaced icosphere, 162 vertices), float64."""
    return bumpy_sphere()


def pytest_configure(config):
    # torch flags every sparse CSR construction as beta; torchflow filters it, pytest resets filters.
    config.addinivalue_line("filterwarnings", "ignore:Sparse CSR tensor support is in beta:UserWarning")
    # A mark of scipy's test_expm_multiply.py, which test_scipy_suite.py runs.
    config.addinivalue_line("markers", "fail_slow(seconds): scipy's mark for a slow test (unused here)")
