"""`python -m vmc_torch.evaluate checkpoint=PATH task=isolated|line|ellipse|csv [criterion=la|ma|mc]
[fine_steps=INT] [online=true|false] [neighbourhood=true|false] [task.path=FILE.csv]
[reach.<option>=VALUE]` (the learner's test-time options, e.g. reach.probe=0 for model=sc)

Loads a checkpoint (the plant and learner are rebuilt from the config stored in it), runs the
task, writes results.json (DESIGN.md schema) and, for trajectories, trajectory_<task>_<crit>.csv.
A thin shell: the work is vmc_torch.pipeline's.
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from . import pipeline
from .cli import entry_point, print_table, start_run
from .config import validate_evaluate_app
from .imperfect import make_true_plant
from .learners import UnitPlant
from .tasks import csv_points, ellipse_points, line_points

TRAJECTORIES = {"line": lambda cfg, plant: line_points(cfg.task.n_points or 600),
                "ellipse": lambda cfg, plant: ellipse_points(cfg.task.n_points or 628),
                "csv": lambda cfg, plant: csv_points(cfg.task.path, plant)}


def write_trajectory(path: Path, points, errors, theta, plant, seeds) -> None:
    reached = plant.position(theta)  # [S, P, 3]
    with path.open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["seed", "point", "target_x", "target_y", "target_z", "reached_x", "reached_y", "reached_z"]
                     + [f"theta{j + 1}" for j in range(theta.shape[-1])])
        for s, seed in enumerate(seeds):
            for p in range(points.shape[0]):
                out.writerow([seed, p] + [f"{v:.6f}" for v in points[p].tolist()]
                             + [f"{v:.6f}" for v in reached[s, p].tolist()] + [f"{v:.6f}" for v in theta[s, p].tolist()])


@entry_point("evaluate")
def main(cfg) -> None:
    validate_evaluate_app(cfg)
    device, dtype, run_dir = start_run(cfg)
    reach = {k: v for k, v in OmegaConf.to_container(cfg.reach).items() if v is not None}
    loaded = pipeline.load(cfg.checkpoint, device, dtype, reach)
    learner, plant, meta = loaded.learner, loaded.plant, loaded.meta
    trained_on = plant
    deploy = {"plant": cfg.deploy}
    if cfg.deploy == "imperfect":  # run where it was not trained: the network keeps its own units
        imp = OmegaConf.to_container(cfg.imperfect)
        plant = make_true_plant(plant, generator=torch.Generator().manual_seed(imp.pop("seed")), **imp)
        deploy.update(plant.imperfection, seed=cfg.imperfect.seed)
    limiter = learner.limiter if cfg.limiter is None else cfg.limiter
    uplant = UnitPlant(plant, limiter=limiter, generator=torch.Generator(device=device).manual_seed(cfg.seed),
                       normaliser=trained_on.normaliser)
    criteria = [cfg.criterion] if cfg.criterion else list(loaded.config["eval"]["criteria"])
    name = cfg.task.name
    t0 = time.perf_counter()
    report = {}
    if name == "isolated":
        errors = pipeline.evaluate_isolated(learner, plant, cfg.n_test, criteria, cfg.fine_steps, cfg.seed, cfg.chunk,
                                            limiter=limiter, noise_seed=cfg.seed, normaliser=trained_on.normaliser)
        report = pipeline.reports(errors, cfg.report_step)
    else:
        points = TRAJECTORIES[name](cfg, plant)
        for c in criteria:
            if cfg.online:  # each criterion starts from the trained network
                learner = pipeline.load(cfg.checkpoint, device, dtype, reach).learner
            errors, theta = pipeline.track(learner, uplant, points, c, cfg.fine_steps, cfg.online, cfg.neighbourhood,
                                           cfg.sigma)
            report[c] = pipeline.reports({c: errors}, cfg.report_step)[c]
            # joint continuity along the path: the largest jump between consecutive points (rad)
            report[c]["max_joint_jump_rad"] = float((theta[:, 1:] - theta[:, :-1]).abs().max()) if theta.shape[1] > 1 else 0.0
            write_trajectory(run_dir / f"trajectory_{name}_{c}.csv", points, errors, theta, plant, meta["seeds"])
    results = {"model": meta["model"], "n_seeds": meta["n_seeds"], "seeds": meta["seeds"],
               "n_train": meta["step"], "device": str(device), "checkpoint": str(cfg.checkpoint),
               "plant": meta["plant"], "n_test": cfg.n_test if name == "isolated" else None,
               "online": bool(cfg.online), "neighbourhood": bool(cfg.neighbourhood), "reach": reach, "deploy": deploy,
               "eval_seconds": time.perf_counter() - t0, "tasks": {name: report}}
    (run_dir / "results.json").write_text(json.dumps(results, indent=2))
    print_table(report, run_dir, name, tensorboard=False)


if __name__ == "__main__":
    main()
