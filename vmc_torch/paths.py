"""Where the shipped config and URDF files are, in a source checkout and in an installed copy."""
from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _shipped(name: str) -> Path:
    # Installed: conf/ and urdf/ are mapped into the package (pyproject package-dir);
    # source checkout or editable install: they sit beside the package.
    for candidate in (_PKG / name, _PKG.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"vmc_torch is missing its {name}/ folder (looked in {_PKG} and {_PKG.parent})")


def conf_dir() -> Path:
    return _shipped("conf")


def urdf_dir() -> Path:
    return _shipped("urdf")


def resolve_urdf(path: str | Path) -> Path:
    """A URDF path as given (absolute, or relative to the working directory), else one shipped in urdf/."""
    p = Path(path).expanduser()
    if p.is_file() or p.is_absolute():
        return p
    shipped = urdf_dir() / p
    return shipped if shipped.is_file() else p
