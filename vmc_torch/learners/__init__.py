"""Learner registry: `model=ksom | sc_paper` (and `sc`, the improved learner, when it lands)."""
from __future__ import annotations

from typing import Dict, Type

from ..errors import ConfigError
from .base import Learner, ReachResult, UnitPlant
from .ksom import KSOM
from .subcluster import SubclusterSOM

LEARNERS: Dict[str, Type[Learner]] = {"ksom": KSOM, "sc_paper": SubclusterSOM}


def get_learner(name: str) -> Type[Learner]:
    if name not in LEARNERS:
        raise ConfigError(f"model {name!r} not supported. Available: {', '.join(LEARNERS)}")
    return LEARNERS[name]


__all__ = ["Learner", "KSOM", "SubclusterSOM", "UnitPlant", "ReachResult", "LEARNERS", "get_learner"]
