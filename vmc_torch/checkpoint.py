"""Checkpoints: tensors only (safetensors), with the config and a plant fingerprint in metadata.

Nothing is ever unpickled; a corrupt file or one from another learner, lattice or plant is
refused with one line.  Every file a user or a later run reads (checkpoints, results.json,
aggregate.md/csv, trajectory CSVs) is written through `atomic_path`: a reader sees the previous
file or the new one, never half of one.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Dict, Iterator, Tuple

from .errors import CheckpointError

if TYPE_CHECKING:  # (no torch import at run time: aggregate writes through atomic_path without it)
    import torch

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


TEMP_MARK = ".tmp-"  # in the name of a file being written (`atomic_path`); readers skip such names


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """`with atomic_path(p) as tmp: write(tmp)`: the writer fills a temporary file in p's folder
    (`.<name>.tmp-<pid>`), which is flushed to disk and renamed onto p (os.replace, atomic on
    one file system) when the block ends; an error (or a kill) leaves p as it was."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}")
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:  # the data on disk before the name points at it (a power cut leaves no empty file)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_atomic(path: str | Path, text: str | bytes) -> None:
    """Write a text (or bytes) file through `atomic_path`."""
    with atomic_path(path) as tmp:
        if isinstance(text, bytes):
            tmp.write_bytes(text)
        else:
            tmp.write_text(text)


def remove_stale_temps(folder: str | Path) -> None:
    """Delete temporary files a killed writer left in `folder` (names with TEMP_MARK)."""
    for p in Path(folder).glob(f".*{TEMP_MARK}*"):
        with contextlib.suppress(OSError):
            p.unlink()


def save(path: str | Path, state: Dict[str, torch.Tensor], meta: Dict) -> None:
    """A safetensors file of `state` (moved to the CPU) with `meta` (JSON) in its metadata, written
    atomically."""
    from safetensors.torch import save_file

    tensors = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": FORMAT, "meta": json.dumps(meta, sort_keys=True, default=str)})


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
