"""What hides the LED along sim2real's rendered circle and line: the arm's link, or part of it.

    python scripts/render_occlusion.py [--out results/rendered_sim2real_occlusion.json]

Rebuilds `scripts/sim2real.py --real rendered`'s calibrated model and sc network (same seeds: the
same network), tracks the circle and the line on the rendered plant, and for the configuration
each point ended in renders both cameras with pybullet's link segmentation: what is at the LED's
projected pixel (the LED itself: then only part of it is seen, or another look of the point was
unseen; else the arm link in front of it; pybullet link index i = the child of joint i).
"""
import argparse
import collections
import json
import time

import torch

from vmc_torch import pipeline
from vmc_torch.checkpoint import write_atomic
from vmc_torch.render import RenderedUnitPlant, calibration_detections
from vmc_torch.sim2real import Settings, calibrated_plant, deployment_tasks, rendered_plants
from vmc_torch.tracking import TrackOptions, track_path

torch.set_num_threads(1)

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("--out", default="results/rendered_sim2real_occlusion.json")
args = ap.parse_args()
s = Settings(real="rendered")
nominal, real, _ = rendered_plants(s, torch.float32)
cal, _ = calibrated_plant(real.model, nominal, s.n_calib, s.seed, s.calib_world, lambda *a: None,
                          detections=lambda n, g: calibration_detections(real, n, g))
t0 = time.time()
net = pipeline.train(cal, {"name": "sc"}, [0], s.n_train, workers=1).learner
print("trained", time.time() - t0, flush=True)
_, paths = deployment_tasks(real, s.n_targets, s.n_path, s.seed)
pb = real.scene.pb
out = {}
for name in ("line", "circle"):
    x = paths[name]
    up = RenderedUnitPlant(real, limiter=net.limiter, normaliser=cal.normaliser)
    e, th, ex = next(iter(track_path(net, up, real.project(x), x, ["la"], 1, False, TrackOptions(), closed=name == "circle").values()))
    unseen = ex["unseen"][0]
    causes = collections.Counter()
    for p in range(th.shape[1]):  # the configuration each point ended in
        q = real.robot.full_angles(th[0, p].double()).tolist()
        real.scene.set_joints(q)
        xl = real.scene.led_position()
        for k, cam in enumerate(real.scene.cameras):
            _, seg = real.scene.render(k, links=True)
            uv = real.model.rig.cameras[k].project(torch.as_tensor(xl, dtype=torch.float32)).tolist()
            c, r = int(uv[0]), int(uv[1])
            if not (0 <= c < cam.width and 0 <= r < cam.height):
                causes[(bool(unseen[p]), k, "out of frame")] += 1
                continue
            v = int(seg[r, c])
            body, link = (v & ((1 << 24) - 1), (v >> 24) - 1) if v >= 0 else (-1, -2)
            link_name = pb.getJointInfo(real.scene.arm, link, physicsClientId=real.scene.client)[12].decode() if link >= 0 else "base"
            what = "led" if body == real.scene.led else (f"arm link {link_name}" if body == real.scene.arm else "background")
            causes[(bool(unseen[p]), k, what)] += 1
    out[name] = {"unseen_points": int(unseen.sum()), "points": int(unseen.numel()),
                 "px_kept": float(e["pixel"][1, 0][~unseen].mean()) if bool((~unseen).any()) else None,
                 "causes": {f"{'unseen' if a else 'seen'} point, camera {k}: {w}": n for (a, k, w), n in sorted(causes.items())}}
    print(name, json.dumps(out[name], indent=1), flush=True)
write_atomic(args.out, json.dumps(out, indent=1))
