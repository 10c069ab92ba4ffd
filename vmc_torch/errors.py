"""Errors for bad input: each carries one line naming the bad value and what was expected.

Entry points catch `VmcError` and print `error: <message>` with a non-zero exit, no traceback.
"""


class VmcError(ValueError):
    """Base class: bad input from a file, the CLI or a public argument."""


class RobotError(VmcError):
    """A missing or malformed URDF, an unknown link or joint."""


class CameraError(VmcError):
    """A camera parameter out of range (non-positive focal length, image size, ...)."""


class ConfigError(VmcError):
    """A config value out of range or of the wrong kind."""


class CheckpointError(VmcError):
    """A checkpoint that is corrupt or was trained with another lattice, learner or plant."""


class DataError(VmcError):
    """A data file or tensor with the wrong shape, non-numeric or non-finite values."""


def check_last_dim(x, size: int, name: str) -> None:
    """Raise `ValueError` unless `x` is a tensor whose last dimension is `size` (shape check only:
    cheap, no device sync, safe in hot paths)."""
    shape = tuple(getattr(x, "shape", ()))
    if not shape or shape[-1] != size:
        raise ValueError(f"{name} must have shape [..., {size}], got {list(shape)}")
