"""The plant: what the arm does and what the two cameras see.

theta [..., n] rad --Robot--> x [..., 3] m --StereoRig--> u [..., 4] px, with visibility, the
workspace box, optional sensor noise, and sampling of reachable, visible training data.
The plant knows no learner.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from ..camera import StereoRig
from ..errors import ConfigError, check_last_dim
from ..normalise import Normaliser
from ..paths import conf_dir, resolve_urdf
from ..robot import Robot

# Paper §5.1 / Table II: the Cartesian workspace box, metres.
BOX_LO = (-0.3, 0.3, 0.0)
BOX_HI = (0.3, 0.8, 0.5)


@dataclass
class SensorNoise:
    """Image-measurement noise: Gaussian centroid noise (std, px) then rounding to whole pixels."""

    std_px: float = 0.0
    round_px: bool = False

    def __post_init__(self):
        if not (self.std_px >= 0.0 and self.std_px < float("inf")):
            raise ConfigError(f"plant.noise_px must be a finite value >= 0 px, got {self.std_px}")

    @property
    def active(self) -> bool:
        return self.std_px > 0 or self.round_px


class Plant:
    """Robot + stereo rig + workspace box.  All methods take any leading batch shape."""

    def __init__(self, robot: Robot, rig: StereoRig, box_lo: Sequence[float] = BOX_LO,
                 box_hi: Sequence[float] = BOX_HI, noise: SensorNoise | None = None):
        if len(box_lo) != 3 or len(box_hi) != 3 or not all(lo < hi for lo, hi in zip(box_lo, box_hi)):
            raise ConfigError(f"plant box must be 3 lower < 3 upper bounds in m, got lo={list(box_lo)} hi={list(box_hi)}")
        self.robot = robot
        self.rig = copy.deepcopy(rig).to(device=robot.device, dtype=robot.dtype)  # nn.Module.to is in place
        self.box_lo = torch.tensor(box_lo, dtype=robot.dtype, device=robot.device)  # [3] m
        self.box_hi = torch.tensor(box_hi, dtype=robot.dtype, device=robot.device)  # [3] m
        self.noise = noise or SensorNoise()
        self.refresh()
        self.normaliser = Normaliser(robot.lower, robot.upper, self.rig.image_size.to(robot.lower))

    def refresh(self) -> None:
        """Rebuild the fast projection after the rig's parameters changed (calibration)."""
        self.view = self.rig.frozen(dtype=self.robot.dtype, device=self.robot.device)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] m -> [..., 4] px through the rig (fast path; differentiable in x)."""
        return self.view.project(x)

    # ------------------------------------------------------------------ construction
    @classmethod
    def default(cls, device="cpu", dtype=torch.float32) -> "Plant":
        """The PowerCube URDF of Table I/II and the default rig of conf/camera/default.yaml."""
        import yaml  # shipped with hydra's omegaconf

        camera_cfg = yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())
        return cls.from_config({"urdf": "powercube.urdf", "end_link": "tool"}, camera_cfg, {},
                               device=device, dtype=dtype)

    @classmethod
    def from_config(cls, robot_cfg: Mapping, camera_cfg: Mapping, plant_cfg: Mapping,
                    device="cpu", dtype=torch.float32) -> "Plant":
        """Plain mappings (entry points convert their Hydra config): robot {urdf, end_link,
        learned_joints?}, camera {cameras: [...]}, plant {box_lo?, box_hi?, noise_px?, round_px?}."""
        robot = Robot.from_urdf(resolve_urdf(robot_cfg["urdf"]), end_link=robot_cfg.get("end_link", "tool"),
                                learned_joints=robot_cfg.get("learned_joints"),
                                dtype=dtype, device=device)
        rig = StereoRig.from_config(camera_cfg, dtype=dtype, device=device)
        noise = SensorNoise(float(plant_cfg.get("noise_px", 0.0)), bool(plant_cfg.get("round_px", False)))
        return cls(robot, rig, plant_cfg.get("box_lo", BOX_LO), plant_cfg.get("box_hi", BOX_HI), noise)

    def to(self, device=None, dtype=None) -> "Plant":
        robot = self.robot.to(device=device, dtype=dtype)
        return Plant(robot, self.rig, self.box_lo.tolist(), self.box_hi.tolist(), self.noise)

    # ------------------------------------------------------------------ the forward map, Eq. (3)
    @property
    def lower(self) -> torch.Tensor:
        """[n] rad: lower limits of the learned joints."""
        return self.robot.lower

    @property
    def upper(self) -> torch.Tensor:
        return self.robot.upper

    @property
    def n_joints(self) -> int:
        return self.robot.n_learned

    @property
    def device(self):
        return self.robot.device

    @property
    def dtype(self):
        return self.robot.dtype

    def position(self, theta: torch.Tensor) -> torch.Tensor:
        """[..., n] rad -> [..., 3] m (fused forward kinematics, Eq. (1) for the PowerCube)."""
        return self.robot.position(theta)

    def image(self, theta: torch.Tensor) -> torch.Tensor:
        """[..., n] rad -> [..., 4] px, noise-free: u = f(theta), Eq. (3)."""
        return self.view.project(self.robot.position(theta))

    def observe(self, theta: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """What the cameras report for the arm at theta: image(theta) plus sensor noise, [..., 4] px."""
        u = self.image(theta)
        return self.add_noise(u, generator)

    def add_noise(self, u: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        if self.noise.std_px > 0:
            u = u + self.noise.std_px * torch.randn(u.shape, generator=generator, device=u.device, dtype=u.dtype)
        if self.noise.round_px:
            u = torch.round(u)
        return u

    def projection_jacobian(self, x: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """d project / d x [..., 4, 3] px/m at x [..., 3] m, by central differences in float64."""
        x = x.to(torch.float64)
        proj = lambda y: self.view.project(y.to(self.dtype)).to(torch.float64)
        eye = torch.eye(3, dtype=torch.float64, device=x.device)
        return torch.stack([(proj(x + eps * eye[i]) - proj(x - eps * eye[i])) / (2 * eps) for i in range(3)], -1)

    def triangulate(self, u: torch.Tensor, iters: int = 10) -> torch.Tensor:
        """The world point [..., 3] m (float64) the two cameras see at u [..., 4] px: least squares
        by Gauss-Newton from the workspace box's centre."""
        u = u.to(device=self.device, dtype=torch.float64)
        x = ((self.box_lo + self.box_hi) / 2).to(torch.float64).expand(*u.shape[:-1], 3).clone()
        for _ in range(iters):  # Gauss-Newton iterations, not a batch axis
            r = u - self.view.project(x.to(self.dtype)).to(torch.float64)
            J = self.projection_jacobian(x)  # [..., 4, 3]: full column rank where two cameras see x
            # the normal equations (solve_ex: no host sync, unlike lstsq, whose output shape is data-dependent)
            JT = J.transpose(-1, -2)
            x = x + torch.linalg.solve_ex(JT @ J, JT @ r.unsqueeze(-1))[0].squeeze(-1)
        return x

    def in_box(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] m -> [...] bool: inside the workspace box."""
        check_last_dim(x, 3, "x")
        return ((x >= self.box_lo.to(x)) & (x <= self.box_hi.to(x))).all(dim=-1)

    def valid(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] m -> [...] bool: inside the box and seen by both cameras.  Only the points in
        the box are projected (a boolean index, a host sync: eager data code only): ~3 % of uniform
        joint draws land in the box, and projecting every draw cost as much as its FK."""
        inside = self.in_box(x)
        return inside.masked_scatter(inside, self.view.visible(x[inside]))

    # ------------------------------------------------------------------ data
    def sample_joints(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """[n, n_joints] rad, uniform within the joint limits."""
        r = torch.rand((n, self.n_joints), generator=generator, device=self.device, dtype=self.dtype)
        return self.lower + (self.upper - self.lower) * r

    def sample_workspace(self, n: int, generator: torch.Generator | None = None, chunk: int = 1 << 18):
        """Draw joint angles uniformly within the limits and keep those whose end effector is in
        the box and visible in both images (§5.1), until n are kept.

        Returns theta [n, n_joints] rad, x [n, 3] m, u [n, 4] px (u observed: with sensor noise if
        configured). Reproducible from `generator` (on the plant's device).
        """
        theta, x = self.sample_where(n, self.valid, generator, chunk, "lands in the box and both images",
                                     "sample_workspace")
        return theta, x, self.add_noise(self.view.project(x), generator)

    def sample_where(self, n: int, keep, generator: torch.Generator | None = None, chunk: int = 1 << 18,
                     what: str = "is kept", caller: str = "sample_where"):
        """The rejection sampler every data source uses: joint draws uniform within the limits,
        kept where keep(x [m, 3] m) -> [m] bool, until n are kept: theta [n, n_joints] rad, x [n, 3] m.
        Reproducible from `generator`; refuses (one line) when 64 chunks keep nothing."""
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ConfigError(f"{caller} needs n >= 1 samples, got {n}")
        kept_theta, kept_x, total = [], [], 0
        while total < n:  # data generation, not a train step: one host sync per chunk is fine
            theta = self.sample_joints(chunk, generator)
            x = self.position(theta)
            mask = keep(x)
            kept_theta.append(theta[mask])
            kept_x.append(x[mask])
            total += kept_theta[-1].shape[0]
            if total == 0 and len(kept_theta) >= 64:
                raise ConfigError(f"{caller}: no joint draw {what}; check the camera rig and the plant box")
        return torch.cat(kept_theta)[:int(n)], torch.cat(kept_x)[:int(n)]

    def workspace_fraction(self, n_draws: int = 200_000, generator: torch.Generator | None = None) -> float:
        """Fraction of uniform joint draws that land in the box and in both images."""
        if int(n_draws) != n_draws or n_draws < 1:
            raise ConfigError(f"workspace_fraction needs n_draws >= 1, got {n_draws}")
        theta = self.sample_joints(n_draws, generator)
        return self.valid(self.position(theta)).to(torch.float64).mean().item()

    def describe(self) -> str:
        lo, hi = self.box_lo.tolist(), self.box_hi.tolist()
        lines = [self.robot.describe(), self.rig.describe(),
                 "workspace box (m): " + ", ".join(f"{a} in [{lo[i]:g}, {hi[i]:g}]" for i, a in enumerate("xyz")),
                 f"sensor noise: {self.noise.std_px:g} px gaussian, rounding {'on' if self.noise.round_px else 'off'}"]
        return "\n".join(lines)
