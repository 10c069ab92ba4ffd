"""Tsai calibration from rendered detections, against the rig that rendered them.

    python scripts/render_calibration.py [--n 300] [--n-check 100] [--seed 0]
        [--out results/rendered_calibration.json]

The PowerCube carries its LED (3 cm beyond the tool) to random configurations both cameras of the
default rig see; pybullet renders both images (vmc_torch.render) and the LED's measured centroids
with pybullet's LED positions are the points (the same as `python -m vmc_torch.calibrate
make_data=true rendered=true`). Each camera is calibrated (vmc_torch.calibration: Tsai linear
stage + Levenberg-Marquardt) on n points and checked on n_check held-out ones; the recovered
camera is compared with the rendering one (calibration.parameter_errors: f_rel, eye_mm, ...).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import torch

from vmc_torch.calibration import calibrate, parameter_errors, reprojection_error
from vmc_torch.camera import StereoRig
from vmc_torch.checkpoint import write_atomic
from vmc_torch.render import RenderedPlant, arm_config, calibration_detections


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--n-check", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/rendered_calibration.json")
    args = ap.parse_args()
    rig = StereoRig.default(dtype=torch.float64)
    plant = RenderedPlant.build(arm_config("powercube"), rig.to_config(), {}, dtype=torch.float64)
    g = torch.Generator().manual_seed(args.seed)
    xw, uv = calibration_detections(plant, args.n, g)
    xc, uc = calibration_detections(plant, args.n_check, g)
    out = {}
    for k, true in enumerate(rig.cameras):
        cam, report = calibrate(xw, uv[k], width=true.width, height=true.height, dx=float(true.dx),
                                dy=float(true.dy), name=true.name)
        out[true.name] = {"train_px": report["train_px"], "check_px": reprojection_error(cam, xc, uc[k]),
                          "errors": parameter_errors(cam, true),
                          "f_mm": float(cam.f.detach()), "kappa1": float(cam.kappa1.detach())}
        print(true.name, json.dumps(out[true.name]), flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out["provenance"] = {"command": f"python scripts/render_calibration.py --n {args.n} --n-check {args.n_check} "
                                    f"--seed {args.seed}", "commit": commit, "load_1min": os.getloadavg()[0],
                         "renders_per_second": plant.renders_per_second,
                         "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    write_atomic(args.out, json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
