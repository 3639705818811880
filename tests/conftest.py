"""Shared pytest fixtures."""

import pytest


@pytest.fixture
def one_torch_thread():
    """Runs a test with one torch thread and restores the previous count."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
