"""Figures people would rather look at (matplotlib, Agg): the lattice in input and joint space
(paper Figs. 4, 5, 10), the sub-cluster histogram (Fig. 8) and error versus fine steps (Fig. 13)."""
from __future__ import annotations

from typing import Dict, Optional

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402


def lattice_input_space(w: torch.Tensor, u_data: Optional[torch.Tensor] = None):
    """w [L, 4] and optional data u [N, 4] (unit): one panel per camera (Fig. 4)."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for cam, ax in enumerate(axes):
        if u_data is not None:
            ax.scatter(u_data[:, 2 * cam], u_data[:, 2 * cam + 1], s=1, c="0.8", label="training inputs")
        ax.scatter(w[:, 2 * cam], w[:, 2 * cam + 1], s=12, marker="s", c="C0", label="w_gamma")
        ax.set_title(f"camera {cam + 1} (normalised px)")
        ax.set_xlim(-1, 1), ax.set_ylim(1, -1)
    axes[0].legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    return fig


def lattice_joint_space(theta: torch.Tensor, theta_data: Optional[torch.Tensor] = None):
    """theta [M, 6] joint vectors of the network (unit), data [N, 6]: joints 1-3 and 4-6 (Figs. 5, 10)."""
    fig = plt.figure(figsize=(10, 4.5))
    for k, (a, b, c) in enumerate([(0, 1, 2), (3, 4, 5)]):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if theta_data is not None:
            ax.scatter(theta_data[:, a], theta_data[:, b], theta_data[:, c], s=1, c="0.8")
        ax.scatter(theta[:, a], theta[:, b], theta[:, c], s=8, marker="s", c="C3")
        ax.set_xlabel(f"theta{a + 1}"), ax.set_ylabel(f"theta{b + 1}"), ax.set_zlabel(f"theta{c + 1}")
        for setl in (ax.set_xlim, ax.set_ylim, ax.set_zlim):
            setl(-1, 1)
        ax.set_title(f"joints {a + 1}-{c + 1} (normalised)")
    fig.tight_layout()
    return fig


def subcluster_histogram(count: torch.Tensor):
    """count [L] sub-clusters per neuron (Fig. 8)."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(range(count.numel()), count.tolist(), width=1.0)
    ax.set_xlabel("neuron"), ax.set_ylabel("sub-clusters N_gamma")
    ax.set_title(f"sub-clusters per neuron: min {int(count.min())}, median {float(count.median()):.0f}, max {int(count.max())}")
    fig.tight_layout()
    return fig


def error_by_step(report: Dict):
    """Mean and median Cartesian error versus fine steps, one line per criterion (Fig. 13)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for c, r in report.items():
        ax.semilogy(r["cartesian_mm_by_step"], "o-", label=f"{c} mean")
        ax.semilogy(r["cartesian_mm_median_by_step"], "x--", label=f"{c} median")
    ax.set_xlabel("fine steps (0 = coarse)"), ax.set_ylabel("Cartesian error (mm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def save(fig, path, close: bool = True) -> None:
    """Write a figure as PNG (atomically: checkpoint.atomic_path) and close it (close=True)."""
    from .checkpoint import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    if close:
        plt.close(fig)


def trajectory_3d(points: torch.Tensor, reached: Dict[str, torch.Tensor]):
    """The path in 3-D (Figs. 14a, 16a): targets points [P, 3] m and the positions reached
    {criterion: [S, P, 3] m}, one panel per criterion; the first seed is drawn."""
    crits = list(reached)
    fig = plt.figure(figsize=(4.2 * len(crits), 4.2))
    for k, c in enumerate(crits):
        ax = fig.add_subplot(1, len(crits), k + 1, projection="3d")
        p, r = points.numpy(), reached[c][0].numpy()
        ax.plot(p[:, 0], p[:, 1], p[:, 2], "-", c="0.5", lw=3, alpha=0.5, label="target")
        ax.plot(r[:, 0], r[:, 1], r[:, 2], "-", c="C3", lw=1, label="reached (seed 1)")
        err = 1000 * (reached[c] - points).norm(dim=-1)
        ax.set_title(f"{c}: mean {float(err.mean()):.2f} mm over {reached[c].shape[0]} seeds", fontsize=9)
        ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
        if k == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig


def joint_angles(theta: Dict[str, torch.Tensor], lower: Optional[torch.Tensor] = None,
                 upper: Optional[torch.Tensor] = None):
    """The joint angles against the point index (Figs. 14b, 16b): {criterion: [S, P, n] rad}, one
    panel per criterion; the first seed drawn, the spread over seeds (min-max) shaded."""
    crits = list(theta)
    fig, axes = plt.subplots(1, len(crits), figsize=(4.6 * len(crits), 3.8), squeeze=False)
    for k, c in enumerate(crits):
        ax = axes[0, k]
        th = theta[c]
        idx = range(th.shape[1])
        for j in range(th.shape[-1]):
            if th.shape[0] > 1:
                ax.fill_between(idx, th[:, :, j].amin(0).numpy(), th[:, :, j].amax(0).numpy(), color=f"C{j}", alpha=0.12, lw=0)
            ax.plot(idx, th[0, :, j].numpy(), c=f"C{j}", lw=1.2, label=f"theta{j + 1}")
        step = float((th[:, 1:] - th[:, :-1]).abs().max()) if th.shape[1] > 1 else 0.0
        ax.set_title(f"{c}: largest step between points {step:.3f} rad", fontsize=9)
        ax.set_xlabel("point"), ax.set_ylabel("joint angle (rad)")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig
