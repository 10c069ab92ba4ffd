"""Redundancy-resolution criteria (paper §4.4): pick one of a neuron's joint sub-clusters.

A criterion is a function `score(c: Candidates) -> [..., C]` (lower is better); padded slots are
masked out by the caller. Registry names: la (Eq. 29), ma (Eq. 30), mc (Eq. 31); a user callable
with the same signature is accepted wherever a name is.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Union

import torch

from .errors import ConfigError


@dataclass
class Candidates:
    """Every joint-space answer of the winner neuron for each target (normalised units).

    theta_centre [..., C, 6]  sub-cluster centres theta_mu^j
    theta0       [..., C, 6]  coarse outputs theta_mu^j + A_mu^j (u_t - w_mu), Eq. (23)/(27)
    A            [..., C, 6, 4] local inverse image Jacobians A_mu^j
    mask         [..., C] bool  live sub-clusters (j < N_mu)
    cond         [..., C]       condition numbers of A_mu^j
    theta_current [..., 6] or None: the arm's present configuration (lazy arm)
    """

    theta_centre: torch.Tensor
    theta0: torch.Tensor
    A: torch.Tensor
    mask: torch.Tensor
    cond: torch.Tensor
    theta_current: Optional[torch.Tensor] = None


def lazy_arm(c: Candidates) -> torch.Tensor:
    """Eq. (29): beta = argmin_j ||theta_mu^j - theta_c||."""
    if c.theta_current is None:
        raise ConfigError("criterion 'la' needs the current configuration theta_current")
    return (c.theta_centre - c.theta_current.unsqueeze(-2)).norm(dim=-1)


def min_angle_norm(c: Candidates) -> torch.Tensor:
    """Eq. (30): beta = argmin_j ||theta_mu^j|| (normalised joint space)."""
    return c.theta_centre.norm(dim=-1)


def min_condition_number(c: Candidates) -> torch.Tensor:
    """Eq. (31): beta = argmin_j cond(A_mu^j)."""
    return c.cond


CRITERIA: Dict[str, Callable[[Candidates], torch.Tensor]] = {
    "la": lazy_arm,
    "ma": min_angle_norm,
    "mc": min_condition_number,
}

Criterion = Union[str, Callable[[Candidates], torch.Tensor]]


def get_criterion(criterion: Criterion) -> Callable[[Candidates], torch.Tensor]:
    if callable(criterion):
        return criterion
    if criterion not in CRITERIA:
        raise ConfigError(f"criterion {criterion!r} not supported. Available: {', '.join(CRITERIA)} or a callable")
    return CRITERIA[criterion]


def choose(c: Candidates, criterion: Criterion) -> torch.Tensor:
    """Index beta [...] of the chosen live sub-cluster (argmin of the masked score)."""
    score = get_criterion(criterion)(c)
    score = torch.where(c.mask, score, torch.full_like(score, float("inf")))
    return score.argmin(dim=-1)


def condition_number(A: torch.Tensor) -> torch.Tensor:
    """cond(A) = sigma_max / sigma_min for A [..., 6, 4]; inf where A is rank deficient."""
    s = torch.linalg.svdvals(A)
    return s[..., 0] / s[..., -1]
