"""`python -m vmc_torch.plant [robot.urdf=PATH robot.end_link=NAME camera=... device=...]`

Prints the arm, the rig, mm per pixel at the workspace centre, and the fraction of uniform joint
draws whose end effector lands in the workspace box and in both images.
"""
from __future__ import annotations

import time

import torch
from omegaconf import OmegaConf

from ..cli import entry_point, resolve_device, resolve_dtype
from ..config import validate_plant_app
from . import Plant


@entry_point("plant")
def main(cfg) -> None:
    validate_plant_app(cfg)
    device, dtype = resolve_device(cfg.device), resolve_dtype(cfg.dtype)
    plant = Plant.from_config(OmegaConf.to_container(cfg.robot), OmegaConf.to_container(cfg.camera),
                              OmegaConf.to_container(cfg.plant), device=device, dtype=dtype)
    print(plant.describe())
    centre = (plant.box_lo + plant.box_hi) / 2
    print(f"mm per pixel at the workspace centre {[round(v, 3) for v in centre.tolist()]} m: "
          f"{plant.rig.mm_per_px(centre):.2f} mm/px  (sqrt(3/||du/dx||_F^2), the ratio Table III reports)")
    g = torch.Generator(device=device).manual_seed(cfg.seed)
    fraction = plant.workspace_fraction(cfg.n_draws, generator=g)
    print(f"joint draws landing in the box and both images: {100 * fraction:.2f} % of {cfg.n_draws}")
    t0 = time.perf_counter()
    plant.sample_workspace(50_000, generator=g)
    if device.type == "cuda":
        torch.cuda.synchronize()
    print(f"sample_workspace(50000): {time.perf_counter() - t0:.2f} s on {device} ({cfg.dtype})")


if __name__ == "__main__":
    main()
