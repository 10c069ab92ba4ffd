"""The fixed +-1 normalisation of joint angles and pixels (paper §5.1), and its inverse.

Joint angles are scaled by the joint limits and pixels by the image size; both maps are affine
and fixed (they never depend on data), so a network trained on one rig of the same size and
limits reads the same numbers. Learners work in these units; plants and metrics speak rad and px.
"""
from __future__ import annotations

import torch

from .errors import check_last_dim


class Normaliser:
    """theta_unit = 2 (theta - lower) / (upper - lower) - 1;  u_unit = 2 u / image_size - 1.

    lower, upper: [n] rad; image_size: [4] px, (w1, h1, w2, h2).
    """

    def __init__(self, lower: torch.Tensor, upper: torch.Tensor, image_size: torch.Tensor):
        self.theta_lower = lower
        self.theta_range = upper - lower  # [n] rad; written as in the docstring so limits map to exactly +-1
        self.theta_half = self.theta_range / 2  # [n] rad per unit
        self.u_half = torch.as_tensor(image_size, dtype=lower.dtype, device=lower.device) / 2  # [4] px per unit

    def to(self, device=None, dtype=None) -> "Normaliser":
        out = Normaliser.__new__(Normaliser)
        for k, v in vars(self).items():
            setattr(out, k, v.to(device=device, dtype=dtype))
        return out

    def theta_to_unit(self, theta: torch.Tensor) -> torch.Tensor:
        """[..., n] rad -> [..., n] in [-1, 1] within the limits."""
        check_last_dim(theta, self.theta_half.shape[0], "theta")
        return 2 * (theta - self.theta_lower.to(theta)) / self.theta_range.to(theta) - 1

    def theta_from_unit(self, theta_unit: torch.Tensor) -> torch.Tensor:
        check_last_dim(theta_unit, self.theta_half.shape[0], "theta_unit")
        return self.theta_lower.to(theta_unit) + (theta_unit + 1) / 2 * self.theta_range.to(theta_unit)

    def u_to_unit(self, u: torch.Tensor) -> torch.Tensor:
        """[..., 4] px -> [..., 4] in [-1, 1] inside the images."""
        check_last_dim(u, 4, "u")
        return u / self.u_half.to(u) - 1

    def u_from_unit(self, u_unit: torch.Tensor) -> torch.Tensor:
        check_last_dim(u_unit, 4, "u_unit")
        return (u_unit + 1) * self.u_half.to(u_unit)

    def du_to_unit(self, du: torch.Tensor) -> torch.Tensor:
        """A pixel *difference* [..., 4] px -> unit (no offset)."""
        return du / self.u_half.to(du)

    def dtheta_from_unit(self, dtheta_unit: torch.Tensor) -> torch.Tensor:
        return dtheta_unit * self.theta_half.to(dtheta_unit)
