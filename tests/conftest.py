import pytest

from helpers import bumpy_sphere


@pytest.fixture
def bumpy():
    """An irregular closed mesh (randomly displaced icosphere, 162 vertices), float64."""
    return bumpy_sphere()


def pytest_configure(config):
    # torch flags every sparse CSR construction as beta; torchflow filters it, pytest resets filters.
    config.addinivalue_line("filterwarnings", "ignore:Sparse CSR tensor support is in beta:UserWarning")
