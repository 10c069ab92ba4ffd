"""Shared test set-up."""
import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    """One torch thread: the tests' tensors are small, and on a shared 2-core machine OpenMP
    threads that oversubscribe a busy CPU make every elementwise op many times slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
