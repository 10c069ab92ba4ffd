"""Small dense solves for the training step: A = Q R^-1 over a batch of small SPD matrices.

Eagerly, LAPACK's batched Cholesky (potrf + potrs) is the fastest torch has. Compiled, LAPACK
stays an opaque call that costs about 1.7 us per 14 x 14 matrix on this CPU (call overhead: the
arithmetic is ~2,000 flops), 0.83 ms of sc's 2.2 ms step at 10 seeds x 48 slots; the same Cholesky
written out column by column is ~300 pointwise ops over the batch that inductor fuses into one
loop, vectorised across matrices (on a GPU it would be one generated kernel instead of
cuSOLVER's batched small factorisations; not measured: no GPU was lent for this work). The two
agree to float rounding (tests/test_linalg.py).
"""
from __future__ import annotations

import torch

# Compiled, every op over a batch of small items takes its written-out form whatever the batch
# (`written_out`): one formulation for every batch size, so a seed's network does not depend on
# how many seeds share its batch through a switch of arithmetic.
# Cholesky of a matrix that rounding made non-positive: the pivot is floored here instead of
# becoming NaN (LAPACK would stop and leave garbage); an RLS R carries a ridge, so it never binds
SPD_PIVOT_FLOOR = 1e-30


def mat_vec(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """M [..., m, n] times v [..., n] -> [..., m] (batched over the leading axes)."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def written_out(batch: int = 0) -> bool:
    """Whether an op over small items takes its written-out form (this module's solve, the
    plant's forward kinematics by joint, sc's quadratic features): under torch.compile, for any
    batch (`batch` is not read: kept so call sites name what they batch over)."""
    return torch.compiler.is_compiling()


def solve_spd_right(R: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """A = Q R^-1 for R [..., F, F] symmetric positive definite, Q [..., k, F] -> A [..., k, F].

    Under torch.compile: `solve_spd_right_unrolled`;
    otherwise LAPACK, by Cholesky above 4 x 4 (a third faster than LU at 14 x 14), by LU up to it
    (as sc's linear RLS always solved)."""
    if written_out(R.shape[:-2].numel()):
        return solve_spd_right_unrolled(R, Q)
    # the _ex forms: no error check, which is a host sync (R is invertible by construction)
    if R.shape[-1] > 4:
        L = torch.linalg.cholesky_ex(R)[0]
        return torch.cholesky_solve(Q.transpose(-1, -2), L).transpose(-1, -2)
    return torch.linalg.solve_ex(R, Q.transpose(-1, -2))[0].transpose(-1, -2)


def solve_spd_right_unrolled(R: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """`solve_spd_right` written out: R = L L^T column by column, then L y = q and L^T a = y for
    the k rows q of Q at once. Every op is pointwise over the batch, on the lower part of a column
    [F - j, ...] or an entry [...] (for a fixed, small F: F^2 / 2 column ops and k-vector ops, no
    loop over the batch)."""
    F = R.shape[-1]
    R, Q = batch_inner(R), batch_inner(Q)  # [F, F, ...], [k, F, ...]: each entry a contiguous [...]
    col, inv_diag = [], []  # column j of L from the diagonal down, [F - j, ...]; 1 / L[j, j], [...]
    for j in range(F):  # column j: R[j:, j] - sum_k<j L[j:, k] L[j, k], over L[j, j]
        s = R[j:, j]
        for k in range(j):
            s = s - col[k][j - k:] * col[k][j - k]
        inv_diag.append(torch.rsqrt(s[0].clamp_min(SPD_PIVOT_FLOOR)))
        col.append(s * inv_diag[j])
    L = lambda i, k: col[k][i - k]  # L[i, k] for i >= k (the entries above the diagonal are never read)
    y = []
    for i in range(F):  # forward: L y = q (q = Q[:, i], the k rows at once: [k, ...])
        s = Q[:, i]
        for k in range(i):
            s = s - L(i, k) * y[k]
        y.append(s * inv_diag[i])
    a = [None] * F
    for i in reversed(range(F)):  # back: L^T a = y
        s = y[i]
        for k in range(i + 1, F):
            s = s - L(k, i) * a[k]
        a[i] = s * inv_diag[i]
    return torch.stack(a, dim=1).movedim((0, 1), (-2, -1))  # [k, F, ...] -> [..., k, F]


def batch_inner(x: torch.Tensor) -> torch.Tensor:
    """x [..., a, b] -> [a, b, ...] stored contiguously (each entry a contiguous [...])."""
    return x.movedim((-2, -1), (0, 1)).contiguous()
