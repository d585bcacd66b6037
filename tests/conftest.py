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


def pytest_configure(config):
    """Under pytest-xdist each worker takes its share of the cores for torch's threads: two workers with
    two threads each on a 2-core machine spin waiting for each other (small ops up to 30x slower)."""
    import os
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))
