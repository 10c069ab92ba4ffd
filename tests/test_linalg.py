"""vmc_torch.linalg: the written-out SPD solve equals LAPACK's, eagerly and compiled."""
import pytest
import torch

from vmc_torch.linalg import batch_inner, solve_spd_right, solve_spd_right_unrolled


def _spd(*lead, F=14, k=6, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(*lead, 3 * F, F, generator=g, dtype=dtype)
    R = X.transpose(-1, -2) @ X / (3 * F) + 1e-3 * torch.eye(F, dtype=dtype)
    return R, torch.randn(*lead, k, F, generator=g, dtype=dtype)


@pytest.mark.parametrize("F", [1, 4, 14])
def test_unrolled_solve_equals_the_definition(F):
    """A R = Q to rounding, and the same A as LAPACK's solve, for a batch [3, 5] of SPD R."""
    R, Q = _spd(3, 5, F=F)
    A = solve_spd_right_unrolled(R, Q)
    assert A.shape == Q.shape
    assert (A @ R - Q).abs().max() < 1e-10
    ref = torch.linalg.solve(R, Q.transpose(-1, -2)).transpose(-1, -2)
    assert (A - ref).abs().max() < 1e-10


def test_unrolled_solve_hand_worked():
    """R = [[4, 2], [2, 3]] = L L^T with L = [[2, 0], [1, sqrt 2]]; q = [2, 1] R gives a = [2, 1]."""
    R = torch.tensor([[4.0, 2.0], [2.0, 3.0]], dtype=torch.float64)
    Q = torch.tensor([[2.0, 1.0]], dtype=torch.float64) @ R
    assert torch.allclose(solve_spd_right_unrolled(R, Q), torch.tensor([[2.0, 1.0]], dtype=torch.float64))


def test_eager_solve_is_lapack():
    """Eagerly solve_spd_right is LAPACK (bit for bit: results of earlier runs unchanged)."""
    R, Q = _spd(4, F=14, dtype=torch.float32)
    L = torch.linalg.cholesky(R)
    assert torch.equal(solve_spd_right(R, Q), torch.cholesky_solve(Q.transpose(-1, -2), L).transpose(-1, -2))
    R4, Q4 = _spd(4, F=4, dtype=torch.float32)
    assert torch.equal(solve_spd_right(R4, Q4), torch.linalg.solve(R4, Q4.transpose(-1, -2)).transpose(-1, -2))


@pytest.mark.parametrize("lead", [(1,), (2, 16)])
def test_compiled_solve_is_the_written_out_one(lead):
    """Compiled (one graph, any batch: one matrix and 32) solve_spd_right takes the written-out
    solve, no LAPACK call in the graph, and agrees with LAPACK to float32 rounding (dynamo's graph
    run as traced; inductor compiles it inside sc's step, tests/test_compile.py)."""
    torch._dynamo.reset()
    ops = []

    def backend(gm, example_inputs):
        ops.extend(str(n.target) for n in gm.graph.nodes if n.op == "call_function")
        return gm.forward

    R, Q = _spd(*lead, F=14, dtype=torch.float32)
    got = torch.compile(solve_spd_right, fullgraph=True, dynamic=False, backend=backend)(R, Q)
    assert ops and not [op for op in ops if "linalg" in op or "cholesky" in op], ops
    ref = solve_spd_right(R, Q)
    assert ((got - ref).abs().max() / ref.abs().max()) < 1e-5


def test_batch_inner_moves_the_batch_innermost():
    """x [..., a, b] -> [a, b, ...] contiguous: entry (i, j) is x[..., i, j]."""
    x = torch.arange(2 * 3 * 4 * 5.0).view(2, 3, 4, 5)
    y = batch_inner(x)
    assert y.shape == (4, 5, 2, 3) and y.is_contiguous()
    assert torch.equal(y[1, 2], x[..., 1, 2])
