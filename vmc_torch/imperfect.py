"""A "true" plant that differs from the nominal model the way a real lab does (paper §5.2, §5.4).

The network is trained offline on a model (the nominal D-H table, a calibrated rig) and then runs
on the real arm. `make_true_plant` builds that real arm in simulation from a nominal `Plant`:

- link lengths: every non-zero D-H offset d_i (d1, d3, d5, d7 for the PowerCube) is off by
  +-link_mm (sign drawn from the generator); the URDF is regenerated with vmc_torch.dh
  into a temporary directory that lives as long as the plant;
- joint zero offsets: the arm goes to theta + offset when it is commanded theta, each learned
  joint off by +-joint_offset_deg (`OffsetRobot`, a wrapper around the `Robot`);
- cameras: each camera's rx, ry, rz off by +-camera_rot_deg and tx, ty, tz (the world->camera
  translation) off by +-camera_shift_mm (intrinsics unchanged);
- sensor: Gaussian centroid noise of noise_px, then rounding to whole pixels (round_px).

Every perturbed quantity has exactly the configured magnitude, with a random sign, so the
true plant is reproducible from the generator and its distance from the nominal model is known;
the drawn values are kept in `plant.imperfection`. With every magnitude 0 and noise off the
true plant computes exactly what the nominal plant does. Nothing here is used unless called.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Dict, Optional, Sequence

import torch

from . import dh
from .camera import StereoRig
from .errors import ConfigError
from .plant import Plant, SensorNoise
from .robot import Robot

__all__ = ["OffsetRobot", "make_true_plant", "calibration_data", "check_magnitude", "DEFAULTS"]

# The defaults of make_true_plant (documented in results/REPORT.md; conf/plant/imperfect.yaml
# carries only the sensor part, since the plant config schema is box + noise).
DEFAULTS = dict(link_mm=3.0, joint_offset_deg=1.0, camera_shift_mm=5.0, camera_rot_deg=0.3,
                noise_px=0.3, round_px=True)


class OffsetRobot:
    """A Robot whose joints sit `offset` [n_learned] rad away from where they are commanded:
    position(theta) = robot.position(theta + offset). Everything else is the wrapped robot's."""

    def __init__(self, robot: Robot, offset: torch.Tensor):
        self.robot = robot
        self.offset = torch.as_tensor(offset).to(device=robot.device, dtype=robot.dtype)
        if tuple(self.offset.shape) != (robot.n_learned,):
            raise ConfigError(f"joint offset must have shape [{robot.n_learned}], got {list(self.offset.shape)}")

    def __getattr__(self, name):  # only called for attributes not found on the wrapper
        if name == "robot":
            raise AttributeError(name)
        return getattr(self.robot, name)

    def _shift(self, theta: torch.Tensor) -> torch.Tensor:
        return theta + self.offset.to(theta)

    def position(self, theta: torch.Tensor) -> torch.Tensor:
        return self.robot.position(self._shift(theta))

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        return self.robot.jacobian(self._shift(theta))

    def chain_position(self, theta: torch.Tensor) -> torch.Tensor:
        return self.robot.chain_position(self._shift(theta))

    def to(self, device=None, dtype=None) -> "OffsetRobot":
        out = OffsetRobot(self.robot.to(device=device, dtype=dtype), self.offset)
        if hasattr(self, "_tmpdir"):
            out._tmpdir = self._tmpdir
        return out

    def describe(self) -> str:
        deg = ", ".join(f"{math.degrees(v):+.3f}" for v in self.offset.tolist())
        return self.robot.describe() + f"\njoint zero offsets (deg): {deg}"

    def __repr__(self) -> str:
        return f"OffsetRobot({self.robot!r}, offset_deg={[round(math.degrees(v), 4) for v in self.offset.tolist()]})"


def _signs(n: int, generator: Optional[torch.Generator]) -> list:
    """n random signs +-1.0 (CPU draw, reproducible from the generator)."""
    g = generator if (generator is None or generator.device.type == "cpu") else None
    if generator is not None and g is None:  # a device generator: draw there, bring to the host
        r = torch.randint(0, 2, (n,), generator=generator, device=generator.device)
    else:
        r = torch.randint(0, 2, (n,), generator=g)
    return (2.0 * r.to(torch.float64) - 1.0).tolist()


def check_magnitude(name: str, v: float) -> float:
    """A perturbation magnitude: finite and >= 0 (one ConfigError line naming it)."""
    v = float(v)
    if not (math.isfinite(v) and v >= 0):
        raise ConfigError(f"{name} must be a finite value >= 0, got {v}")
    return v


def make_true_plant(nominal: Plant, *, link_mm: float = 3.0, joint_offset_deg: float = 1.0,
                    camera_shift_mm: float = 5.0, camera_rot_deg: float = 0.3, noise_px: float = 0.3,
                    round_px: bool = True, generator: Optional[torch.Generator] = None,
                    dh_table: Optional[Sequence[tuple]] = None,
                    limits_deg: Optional[Sequence[tuple]] = None) -> Plant:
    """A plant that is the nominal one with lab-sized errors (see the module docstring).

    nominal: the model (its URDF must be the D-H arm of `dh_table`, default vmc_torch.dh's
    DH_TABLE / LIMITS_DEG, when link_mm > 0). Magnitudes: link_mm (mm, each non-zero d_i),
    joint_offset_deg (deg, each learned joint), camera_shift_mm (mm, each of tx, ty, tz per
    camera), camera_rot_deg (deg, each of rx, ry, rz per camera); noise_px (px std), round_px.
    Signs come from `generator` in a fixed order: links, joints, cameras.
    Returns a Plant with the nominal box, limits and image size; `plant.imperfection` holds the
    drawn perturbations (mm, deg)."""
    link_mm = check_magnitude("link_mm", link_mm)
    joint_offset_deg = check_magnitude("joint_offset_deg", joint_offset_deg)
    camera_shift_mm = check_magnitude("camera_shift_mm", camera_shift_mm)
    camera_rot_deg = check_magnitude("camera_rot_deg", camera_rot_deg)
    dtype, device = nominal.dtype, nominal.device
    base = nominal.robot.robot if isinstance(nominal.robot, OffsetRobot) else nominal.robot
    info: Dict[str, object] = {"link_mm": link_mm, "joint_offset_deg": joint_offset_deg,
                               "camera_shift_mm": camera_shift_mm, "camera_rot_deg": camera_rot_deg,
                               "noise_px": float(noise_px), "round_px": bool(round_px)}

    # -- links: regenerate the URDF with perturbed d_i
    tmpdir = None
    if link_mm > 0:
        mu = dh
        rows = [tuple(r) for r in (dh_table if dh_table is not None else mu.DH_TABLE)]
        lims = [tuple(r) for r in (limits_deg if limits_deg is not None else mu.LIMITS_DEG)]
        which = [i for i, (_, d, _) in enumerate(rows) if d != 0.0]
        s = _signs(len(which), generator)
        delta = {i: sgn * link_mm / 1000.0 for i, sgn in zip(which, s)}
        new_rows = [(a, d + delta.get(i, 0.0), al) for i, (a, d, al) in enumerate(rows)]
        tmpdir = tempfile.TemporaryDirectory(prefix="vmc_true_plant_")
        kw = dict(end_link=base.end_link, learned_joints=list(base.learned_names), held=dict(base.held),
                  dtype=dtype, device=device)
        # the nominal arm must be the one the table describes, or the perturbation means nothing
        p0 = Path(tmpdir.name) / "nominal.urdf"
        p0.write_text(mu.make_urdf(rows, lims))
        check = Robot.from_urdf(p0, **kw)
        th = nominal.sample_joints(64, torch.Generator(device=device).manual_seed(0))
        if not torch.allclose(check.position(th), base.position(th), atol=1e-5, rtol=0):
            raise ConfigError("link perturbation: the nominal plant's URDF is not the D-H arm of the "
                              "given table (pass dh_table= and limits_deg=, or link_mm=0)")
        path = Path(tmpdir.name) / "true.urdf"
        path.write_text(mu.make_urdf(new_rows, lims))
        robot = Robot.from_urdf(path, **kw)
        info["link_delta_mm"] = {f"d{i + 1}": 1000.0 * v for i, v in delta.items()}
    else:
        robot = base
        info["link_delta_mm"] = {}

    # -- joint zero offsets
    n = robot.n_learned
    s = _signs(n, generator) if joint_offset_deg > 0 else [0.0] * n
    offset = torch.tensor([sgn * math.radians(joint_offset_deg) for sgn in s], dtype=torch.float64)
    robot = OffsetRobot(robot, offset)
    if tmpdir is not None:
        robot._tmpdir = tmpdir  # keep the URDF file alive as long as the robot
    info["joint_offset_deg_drawn"] = [sgn * joint_offset_deg for sgn in s]

    # -- cameras
    cams = []
    info["camera_delta"] = []
    for cam in nominal.rig.to_config()["cameras"]:
        c = dict(cam)
        d = {}
        if camera_rot_deg > 0:
            for k, sgn in zip(("rx", "ry", "rz"), _signs(3, generator)):
                c[k] = cam[k] + sgn * math.radians(camera_rot_deg)
                d[k + "_deg"] = sgn * camera_rot_deg
        if camera_shift_mm > 0:
            for k, sgn in zip(("tx", "ty", "tz"), _signs(3, generator)):
                c[k] = cam[k] + sgn * camera_shift_mm / 1000.0
                d[k + "_mm"] = sgn * camera_shift_mm
        cams.append(c)
        info["camera_delta"].append({"name": cam["name"], **d})
    rig = StereoRig.from_config({"cameras": cams}, dtype=dtype, device=device)

    plant = Plant(robot, rig, nominal.box_lo.tolist(), nominal.box_hi.tolist(),
                  SensorNoise(float(noise_px), bool(round_px)))
    plant.imperfection = info
    return plant


def calibration_data(true_plant: Plant, model: Plant, n: int, generator: Optional[torch.Generator] = None,
                     world: str = "model", chunk: int = 4096):
    """Calibration points as a lab gets them: the arm carries its LED to n random joint
    configurations that both TRUE cameras see; the cameras record where the LED really is (with
    the true plant's sensor noise); the world coordinates the lab pairs them with are what the
    arm's MODEL says (`world="model"`: model.position(theta), wrong by the link and joint-zero
    errors) or the LED's true position (`world="true"`: an exact external measurement).
    Returns xw [n, 3] m, uv [2, n, 2] px (camera k in uv[k])."""
    if world not in ("model", "true"):
        raise ConfigError(f"calibration world must be 'model' or 'true', got {world!r}")
    theta, x_true = true_plant.sample_where(n, true_plant.rig.visible, generator, chunk,
                                            "puts the LED in both true images", "calibration_data")
    with torch.no_grad():
        uv = torch.stack([c.project(x_true) for c in true_plant.rig.cameras])  # [2, n, 2]
    uv = true_plant.add_noise(uv, generator)
    xw = x_true if world == "true" else model.position(theta)
    return xw, uv
