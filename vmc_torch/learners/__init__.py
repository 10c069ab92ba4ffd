"""Learner registry: `model=sc` (the default, vmc_torch's own) | `sc_paper` (§4.2 as written) | `ksom` (§3)
| `ibvs` (the model-based reference: IK + image-Jacobian servoing, no learning).

`build_learner(name, n_seeds, n_train, ...,  **options)` is `LEARNERS[name](..., **options)`: each
learner declares its options (`Learner.Options`, a dataclass) and checks them once.
"""
from __future__ import annotations

from typing import Dict, Type

from ..errors import ConfigError
from .base import Learner, ReachResult, SOMOptions, UnitPlant
from .ibvs import IBVS
from .ksom import KSOM
from .sc import RedundantSOM
from .sc_paper import SubclusterSOM

LEARNERS: Dict[str, Type[Learner]] = {"ksom": KSOM, "sc_paper": SubclusterSOM, "sc": RedundantSOM, "ibvs": IBVS}


def get_learner(name: str) -> Type[Learner]:
    if name not in LEARNERS:
        raise ConfigError(f"model {name!r} not supported. Available: {', '.join(LEARNERS)}")
    return LEARNERS[name]


def build_learner(name: str, n_seeds: int, n_train: int, n_joints: int = 6, device="cpu", dtype=None,
                  **options) -> Learner:
    """The learner `name` with its options (unknown keys and values out of range: one ConfigError line)."""
    import torch

    return get_learner(name)(n_seeds, n_train, n_joints, device, dtype or torch.float32, **options)


__all__ = ["Learner", "SOMOptions", "IBVS", "KSOM", "SubclusterSOM", "RedundantSOM", "UnitPlant", "ReachResult",
           "LEARNERS", "get_learner", "build_learner"]
