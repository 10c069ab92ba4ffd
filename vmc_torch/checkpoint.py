"""Checkpoints: tensors only (safetensors), with the config and a plant fingerprint in metadata.

Nothing is ever unpickled; a corrupt file or one from another learner, lattice or plant is
refused with one line.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Dict, Tuple

import torch

from .errors import CheckpointError

FORMAT = "vmc_torch/1"


def _rounded(value):
    """Floats to 6 significant digits, so the fingerprint is the same in float32 and float64."""
    if isinstance(value, float):
        return float(f"{value:.6g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value


def plant_fingerprint(plant) -> str:
    """A short hash of what the network was trained against: URDF bytes, learned joints and
    limits, the rig's camera parameters and the workspace box (any dtype)."""
    h = hashlib.sha256()
    h.update(Path(plant.robot.urdf_path).read_bytes())
    h.update(json.dumps(_rounded({"joints": plant.robot.learned_names, "end": plant.robot.end_link,
                                  "lower": plant.lower.tolist(), "upper": plant.upper.tolist(),
                                  "rig": plant.rig.to_config(),
                                  "box": [plant.box_lo.tolist(), plant.box_hi.tolist()]}),
                        sort_keys=True).encode())
    return h.hexdigest()[:16]


def save(path: str | Path, state: Dict[str, torch.Tensor], meta: Dict) -> None:
    from safetensors.torch import save_file

    tensors = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    save_file(tensors, str(path), metadata={"format": FORMAT, "meta": json.dumps(meta, sort_keys=True, default=str)})


def load(path: str | Path) -> Tuple[Dict[str, torch.Tensor], Dict]:
    """-> (tensors on cpu, meta dict).  CheckpointError for a missing, corrupt or foreign file."""
    from safetensors import safe_open

    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"checkpoint {str(p)!r} does not exist")
    try:
        with safe_open(str(p), framework="pt") as f:
            header = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # safetensors raises several kinds for a damaged file
        raise CheckpointError(f"checkpoint {str(p)!r} is corrupt or not a safetensors file ({type(err).__name__})") from None
    if header.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {str(p)!r} is not a vmc_torch checkpoint (format {header.get('format')!r}, expected {FORMAT!r})")
    try:
        meta = json.loads(header["meta"])
    except (KeyError, json.JSONDecodeError):
        raise CheckpointError(f"checkpoint {str(p)!r} has corrupt metadata") from None
    return tensors, meta


def check_compatible(meta: Dict, *, model: str | None = None, lattice=None, fingerprint: str | None = None,
                     path: str = "checkpoint") -> None:
    if model is not None and meta.get("model") != model:
        raise CheckpointError(f"{path} holds a {meta.get('model')!r} learner, expected {model!r}")
    if lattice is not None and list(meta.get("lattice", [])) != list(lattice):
        raise CheckpointError(f"{path} was trained with lattice {meta.get('lattice')}, expected {list(lattice)}")
    if fingerprint is not None and meta.get("plant") != fingerprint:
        raise CheckpointError(f"{path} was trained with another plant (fingerprint {meta.get('plant')}, "
                              f"this plant is {fingerprint}): different URDF, joints, limits, rig or box")
