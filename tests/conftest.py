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


@pytest.fixture(autouse=True)
def no_step_store(monkeypatch):
    """Compiled steps are not saved to or loaded from the user's step store (vmc_torch.learners.
    compiled.StepStore): tests that trace with other backends stay on them, and a test's results
    do not depend on what an earlier run left there; tests/test_compile.py gives a store of its own."""
    from vmc_torch.learners.compiled import PRECOMPILE_ENV

    monkeypatch.setenv(PRECOMPILE_ENV, "0")
