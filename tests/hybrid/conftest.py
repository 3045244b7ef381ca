import jax
import pytest


@pytest.fixture
def x64():
    """Run the test body with 64-bit floats, restoring the previous setting afterwards."""
    with jax.enable_x64(True):
        yield
