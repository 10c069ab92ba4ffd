"""Error statistics over targets and seeds, in the units of results.json (mm, px, normalised)."""
from __future__ import annotations

from typing import Dict

import torch


def summarise(err: torch.Tensor) -> Dict:
    """err [S, T] -> {mean, median, p99 (over all seeds and targets), std_over_seeds (of the
    per-seed means), per_seed (means)}.  Plain floats for results.json."""
    per_seed = err.mean(dim=1)
    flat = err.reshape(-1).to(torch.float64)
    return {
        "mean": float(per_seed.mean()),
        "median": float(flat.median()),
        "p99": float(torch.quantile(flat, 0.99)) if flat.numel() <= 16_000_000 else float(flat.sort().values[int(0.99 * (flat.numel() - 1))]),
        "std_over_seeds": float(per_seed.std(unbiased=False)) if per_seed.numel() > 1 else 0.0,
        "per_seed": [float(v) for v in per_seed],
    }


def reach_errors(result, x_target: torch.Tensor, u_target_px: torch.Tensor, u_half: torch.Tensor) -> Dict[str, torch.Tensor]:
    """Per step errors of a ReachResult: cartesian_mm [k+1, S, T], pixel [k+1, S, T] (4-D norm,
    px), angle_norm [k+1, S, T] (||theta|| normalised), outside [k+1, S, T]."""
    return {
        "cartesian_mm": 1000 * (result.x - x_target).norm(dim=-1),
        "pixel": ((result.v + 1) * u_half - u_target_px).norm(dim=-1),
        "angle_norm": result.theta.norm(dim=-1),
        "outside": result.outside,
        "theta_final": result.theta[-1],  # [S, T, 6] normalised: the configuration each reach ends in
        "robot_moves": result.robot_moves if result.robot_moves is not None else torch.zeros_like(result.outside[0], dtype=result.x.dtype),
    }


# where the targets are in each reach_errors tensor: [k+1, S, T] per step, [S, T, ...] per target
TARGET_DIM = {"cartesian_mm": 2, "pixel": 2, "angle_norm": 2, "outside": 2, "robot_moves": 1, "theta_final": 1}


def concat_targets(parts):
    """Join reach_errors dicts of consecutive target chunks along their target axis."""
    return {k: torch.cat([p[k] for p in parts], dim=TARGET_DIM[k]) for k in parts[0]}


def criteria_distance(errors: Dict[str, Dict[str, torch.Tensor]]) -> Dict[str, float]:
    """Mean joint-space distance (normalised units) between the final configurations the criteria
    chose for the same targets: {"la-ma": ..., ...}.  Non-zero distances = redundancy kept."""
    names = sorted(errors)
    return {f"{a}-{b}": float((errors[a]["theta_final"] - errors[b]["theta_final"]).norm(dim=-1).mean())
            for i, a in enumerate(names) for b in names[i + 1:]}


def criterion_report(errors: Dict[str, torch.Tensor], report_step: int) -> Dict:
    """The results.json block of one task and criterion (DESIGN.md schema)."""
    k = min(report_step, errors["cartesian_mm"].shape[0] - 1)
    mm = errors["cartesian_mm"]
    return {
        "cartesian_mm": summarise(mm[k]),
        "pixel": summarise(errors["pixel"][k]),
        "angle_norm": summarise(errors["angle_norm"][k]),
        # fraction of outputs (up to the reported step) that asked for angles outside the limits
        "limit_violations": float(errors["outside"][: k + 1].any(dim=0).to(torch.float64).mean()),
        "cartesian_mm_by_step": [float(v) for v in mm.mean(dim=(1, 2))],
        "cartesian_mm_median_by_step": [float(v) for v in mm.reshape(mm.shape[0], -1).to(torch.float64).median(dim=1).values],
        "pixel_by_step": [float(v) for v in errors["pixel"].mean(dim=(1, 2))],
        "report_step": k,
        # robot moves per query for the whole reach (coarse + every fine step, with backtracks)
        "robot_moves_per_query": float(errors["robot_moves"].to(torch.float64).mean()),
    }
