"""A trained checkpoint on the rendered plant, isolated targets, for chosen seeds of it.

    python scripts/render_deploy.py CHECKPOINT [--seeds 0 1 ...] [--n 500] [--fine 3]
        [--criterion la] [--out FILE.json]

The same work as `python -m vmc_torch.evaluate checkpoint=CHECKPOINT deploy=rendered
criterion=la fine_steps=3 n_test=500` (render.deploy_plant + render.evaluate_isolated_rendered),
restricted to some of the checkpoint's seeds (Learner.select_seeds): a reach with sc's probes
makes ~20 looks of 2 renders each, so 4 seeds x 500 targets is ~80,000 renders.
Prints and writes px and mm (pybullet's link state) after each step, and the occlusion shares.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import torch

from vmc_torch import pipeline
from vmc_torch.checkpoint import write_atomic
from vmc_torch.render import deploy_plant, evaluate_isolated_rendered


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="positions on the seed axis (default: all)")
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--fine", type=int, default=3)
    ap.add_argument("--criterion", default="la")
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    loaded = pipeline.load(args.checkpoint)
    learner = loaded.learner if args.seeds is None else loaded.learner.select_seeds(args.seeds)
    plant = deploy_plant(loaded.config)
    t0 = time.perf_counter()
    errors, info = evaluate_isolated_rendered(learner, plant, args.n, [args.criterion], args.fine, args.seed,
                                              normaliser=loaded.plant.normaliser)
    e = errors[args.criterion]
    out = {"checkpoint": args.checkpoint, "seeds": args.seeds, "n_test": args.n, "criterion": args.criterion,
           "pixel_by_step": [float(v) for v in e["pixel"].mean(dim=(1, 2))],
           "pixel_median_by_step": [float(v.median()) for v in e["pixel"].reshape(e["pixel"].shape[0], -1)],
           "cartesian_mm_by_step": [float(v) for v in e["cartesian_mm"].mean(dim=(1, 2))],
           "targets_kept": int(e["pixel"].shape[-1]), "occlusion": info, "seconds": time.perf_counter() - t0,
           "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                    text=True).stdout.strip(), "load_1min": os.getloadavg()[0]}
    print(json.dumps(out, indent=1))
    if args.out:
        write_atomic(args.out, json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
