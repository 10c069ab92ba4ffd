"""Learner registry: `model=sc` (the default, vmc_torch's own) | `sc_paper` (§4.2 as written) | `ksom` (§3)."""
from __future__ import annotations

from typing import Dict, Type

from ..errors import ConfigError
from .base import Learner, ReachResult, UnitPlant
from .ksom import KSOM
from .redundant import RedundantSOM
from .subcluster import SubclusterSOM

LEARNERS: Dict[str, Type[Learner]] = {"ksom": KSOM, "sc_paper": SubclusterSOM, "sc": RedundantSOM}


def get_learner(name: str) -> Type[Learner]:
    if name not in LEARNERS:
        raise ConfigError(f"model {name!r} not supported. Available: {', '.join(LEARNERS)}")
    return LEARNERS[name]


__all__ = ["Learner", "KSOM", "SubclusterSOM", "RedundantSOM", "UnitPlant", "ReachResult", "LEARNERS", "get_learner"]
