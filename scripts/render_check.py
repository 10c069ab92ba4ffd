"""The world model checked against pybullet: rendered LED centroid vs vmc_torch's FK + Tsai.

    python scripts/render_check.py [--n 500] [--seed 0] [--arms powercube iiwa panda]
        [--out results/rendered_check.json] [--figure results/rendered_arms.png]

For each arm (vmc_torch.render.ARMS) draws random configurations in the workspace box that the
analytic rig sees until n of them have the LED seen in both rendered images too (the default rig,
kappa1 applied to the measurement; drawn vs seen reported), and compares the LED's measured
centroid with the analytic projection of the same point for those n.
Writes the statistics (px, 4-D norm and per image; mm of pybullet's link state vs vmc_torch's FK;
renders per second; share not seen) as JSON, and a figure: one rendered frame per camera and arm,
the measured centroid marked (circle) next to the analytic projection (cross).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path

import torch

from vmc_torch.camera import StereoRig
from vmc_torch.checkpoint import write_atomic
from vmc_torch.render import RenderedPlant, arm_config, check_against_model


def stats(t: torch.Tensor) -> dict:
    t = t.to(torch.float64)
    return {"mean": float(t.mean()), "median": float(t.median()), "p99": float(torch.quantile(t, 0.99)),
            "max": float(t.max())}


def figure(plants: dict, path: Path, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(plants), 2, figsize=(8, 3.1 * len(plants)), squeeze=False)
    for row, (name, plant) in enumerate(plants.items()):
        g = torch.Generator().manual_seed(seed + 100)
        for _ in range(20):  # a configuration the LED is seen in by both cameras
            theta = plant.model.sample_where(1, plant.model.valid, g)[0].to(torch.float64)
            u, x, seen, images = plant.look(theta, keep_images=True)
            if bool(seen.all()):
                break
        with torch.no_grad():
            ua = plant.model.rig.project(x.to(plant.dtype))[0]
        for k, ax in enumerate(axes[row]):
            ax.imshow(images[0][k])
            ax.plot(float(u[0, 2 * k]) - 0.5, float(u[0, 2 * k + 1]) - 0.5, "o", mfc="none", mec="r", ms=12)
            ax.plot(float(ua[2 * k]) - 0.5, float(ua[2 * k + 1]) - 0.5, "+", color="b", ms=10)
            ax.set_title(f"{name}, {plant.rig.cameras[k].name}: LED {float(u[0, 2 * k]):.2f}, "
                         f"{float(u[0, 2 * k + 1]):.2f} px", fontsize=8)
            ax.axis("off")
    fig.suptitle("pybullet ER_TINY_RENDERER, default rig; o measured centroid, + FK + Tsai", fontsize=9)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--arms", nargs="+", default=["powercube", "iiwa", "panda"])
    ap.add_argument("--out", default="results/rendered_check.json")
    ap.add_argument("--figure", default="results/rendered_arms.png")
    args = ap.parse_args()
    if args.n < 1:  # (argparse's own one-line error, exit 2)
        ap.error(f"--n must be >= 1 configurations per arm, got {args.n}")
    camera = StereoRig.default().to_config()
    out, plants = {}, {}
    for name in args.arms:
        plant = RenderedPlant.build(arm_config(name), camera, {}, dtype=torch.float64)
        t0 = time.perf_counter()
        r = check_against_model(plant, args.n, torch.Generator().manual_seed(args.seed))
        out[name] = {"drawn": r["drawn"], "seen": r["seen"], "unseen_share": 1 - r["seen"] / r["drawn"],
                     "led_offset_m": plant.led_offset, "led_radius_m": plant.scene.led_radius,
                     "px_4d": stats(r["px"]), "px_per_image": stats(r["px_image"].reshape(-1)),
                     "led_position_mm": stats(r["mm"]), "renders_per_second": plant.renders_per_second,
                     "seconds": time.perf_counter() - t0}
        print(name, json.dumps(out[name]["px_4d"]), f"seen {r['seen']}/{r['drawn']}",
              f"{plant.renders_per_second:.1f} renders/s", flush=True)
        plants[name] = plant
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    out["provenance"] = {"command": "python scripts/render_check.py " + " ".join(
        f"--{k} {' '.join(v) if isinstance(v, list) else v}" for k, v in vars(args).items()),
        "commit": commit, "cpu": platform.processor() or platform.machine(),
        "load_1min": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    write_atomic(args.out, json.dumps(out, indent=2))
    if args.figure:
        figure(plants, Path(args.figure), args.seed)


if __name__ == "__main__":
    main()
