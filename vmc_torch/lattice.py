"""The 3-D Kohonen lattice: neuron coordinates, the Gaussian neighbourhood, and the schedules.

Registries follow MiniSom: an unknown name fails with "X not supported. Available: ...".
"""
from __future__ import annotations

import math
from typing import Callable, Dict, Sequence

import torch

from .errors import ConfigError


class Lattice:
    """A sides[0] x sides[1] x sides[2] grid of neurons; neuron index l = (i * s1 + j) * s2 + k.

    coords [L, 3]: integer lattice positions (as floats) of every neuron.
    """

    def __init__(self, sides: Sequence[int] = (7, 7, 7), device="cpu", dtype=torch.float32):
        sides = tuple(int(s) for s in sides)
        if len(sides) != 3 or any(s < 2 for s in sides):
            raise ConfigError(f"model.lattice must be 3 sides each >= 2, got {list(sides)}")
        self.sides = sides
        axes = [torch.arange(s, device=device, dtype=dtype) for s in sides]
        self.coords = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)  # [L, 3]
        # squared lattice distances between all pairs of neurons, [L, L]
        self.dist2 = torch.cdist(self.coords, self.coords).square()

    @property
    def size(self) -> int:
        return self.coords.shape[0]

    def to(self, device=None, dtype=None) -> "Lattice":
        return Lattice(self.sides, device=device or self.coords.device, dtype=dtype or self.coords.dtype)

    def neighbourhood(self, winner: torch.Tensor, sigma, two_sigma2: bool = True) -> torch.Tensor:
        """h [..., L] = exp(-||r_winner - r_gamma||^2 / (2 sigma^2)) for winner indices [...].

        Eqs. (7), (13) use 2 sigma^2; Eq. (33) writes sigma^2 (two_sigma2=False).
        sigma: float or tensor broadcastable to winner's shape.
        """
        d2 = self.dist2[winner]  # [..., L]
        sigma = torch.as_tensor(sigma, dtype=d2.dtype, device=d2.device)
        denom = (2.0 if two_sigma2 else 1.0) * sigma.square()
        return torch.exp(-d2 / denom.unsqueeze(-1) if denom.dim() else -d2 / denom)

    def window(self, sigma: float, h_min: float) -> torch.Tensor:
        """The lattice offsets o [W, 3] (long) with exp(-||o||^2 / (2 sigma^2)) >= h_min: the only
        neurons a winner's neighbourhood reaches with a weight above h_min (host-side, once per chunk)."""
        reach2 = 2.0 * sigma * sigma * math.log(1.0 / h_min)
        radius = int(math.sqrt(reach2))
        axes = [torch.arange(-min(s - 1, radius), min(s - 1, radius) + 1) for s in self.sides]
        offsets = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        return offsets[offsets.square().sum(-1) <= reach2].to(self.coords.device)

    def neighbours(self, winner: torch.Tensor, offsets: torch.Tensor):
        """The neurons at winner + offsets: (index [..., W] long, inside [..., W] bool, d2 [W]).
        Offsets that leave the lattice point at the winner itself with inside=False (mask them)."""
        side = torch.tensor(self.sides, device=winner.device)
        at = self.coords[winner].long().unsqueeze(-2) + offsets  # [..., W, 3]
        inside = ((at >= 0) & (at < side)).all(-1)
        index = (at[..., 0] * side[1] + at[..., 1]) * side[2] + at[..., 2]
        return torch.where(inside, index, winner.unsqueeze(-1)), inside, offsets.square().sum(-1).to(self.coords)

    def neighbour_jumps(self, values: torch.Tensor) -> torch.Tensor:
        """||values[l] - values[l']|| [..., P] over the P lattice-neighbour pairs (l, l' one step
        apart along an axis) for per-neuron values [..., L, D]: how far apart neighbours' w or
        theta sit, so a map folded across redundant branches shows as a few large jumps."""
        grid = values.reshape(*values.shape[:-2], *self.sides, values.shape[-1])
        first = values.dim() - 2  # the lattice axes of grid are first, first + 1, first + 2
        return torch.cat([grid.diff(dim=first + a).norm(dim=-1).flatten(first) for a in range(3)], dim=-1)


# ---------------------------------------------------------------------------------------- schedules
def exponential(init: float, final: float, t, t_max: float):
    """Eq. (16): eta(t) = eta_init * (eta_fin / eta_init) ** (t / t_max).  t may be a tensor."""
    return init * (final / init) ** (t / t_max)


def constant(init: float, final: float, t, t_max: float):
    """eta(t) = eta_init (ignores eta_fin)."""
    return init + 0.0 * t


def linear(init: float, final: float, t, t_max: float):
    """eta(t) = eta_init + (eta_fin - eta_init) t / t_max."""
    return init + (final - init) * (t / t_max)


SCHEDULES: Dict[str, Callable] = {"exponential": exponential, "constant": constant, "linear": linear}


def get_schedule(name: str) -> Callable:
    if name not in SCHEDULES:
        raise ConfigError(f"schedule {name!r} not supported. Available: {', '.join(SCHEDULES)}")
    return SCHEDULES[name]


class Schedules:
    """The learning-rate and spread schedules of one learner: name -> (init, final), one decay law.

    values(t) -> dict name -> tensor value at step t (t a 0-d tensor, so no host sync).
    """

    def __init__(self, pairs: Dict[str, Sequence[float]], t_max: int, kind: str = "exponential"):
        for name, (init, final) in pairs.items():
            if not (init > 0 and final > 0 and math.isfinite(init) and math.isfinite(final)):
                raise ConfigError(f"model.{name} must be [init, final] with both > 0, got {[init, final]}")
        if t_max < 1:
            raise ConfigError(f"the schedule length (n_train) must be >= 1, got {t_max}")
        self.pairs = {k: (float(v[0]), float(v[1])) for k, v in pairs.items()}
        self.t_max = float(t_max)
        self.kind = kind
        self.law = get_schedule(kind)

    def values(self, t) -> Dict[str, torch.Tensor]:
        return {k: self.law(a, b, t, self.t_max) for k, (a, b) in self.pairs.items()}
