"""Fixtures shared by the test files."""
import pytest
import torch


@pytest.fixture
def one_thread():
    """One torch thread for the small heads: on a loaded 2-core machine two threads make small convolutions
    up to 30x slower (threads spin waiting for each other); restored afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
