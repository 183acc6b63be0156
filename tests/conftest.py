import os
import tempfile
from datetime import timedelta

import pytest
import torch
from hypothesis import settings

from helpers import bumpy_sphere

# Hypothesis profiles (tests/test_fuzz.py): "default" is small and reproducible for every run,
# "nightly" explores afresh; pick one with TORCHFLOW_HYPOTHESIS_PROFILE. database=None in both,
# so that no example database is written into the checkout, and hypothesis's own caches (constants
# of the source, unicode tables) go to the temporary folder unless HYPOTHESIS_STORAGE_DIRECTORY says.
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(tempfile.gettempdir(), "torchflow-hypothesis"))
_EXAMPLE_DEADLINE = timedelta(seconds=5)
settings.register_profile("default", max_examples=25, derandomize=True, database=None, deadline=_EXAMPLE_DEADLINE)
settings.register_profile("nightly", max_examples=500, database=None, deadline=_EXAMPLE_DEADLINE)
settings.load_profile(os.environ.get("TORCHFLOW_HYPOTHESIS_PROFILE", "default"))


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
