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
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from . import pipeline
from .checkpoint import atomic_path, write_atomic
from .cli import entry_point, print_table, start_run
from .config import eval_compile, validate_evaluate_app
from .imperfect import make_true_plant
from .learners import UnitPlant
from .tasks import csv_points, ellipse_points, line_points

TRAJECTORIES = {"line": lambda cfg, plant: line_points(cfg.task.n_points or 600),
                "ellipse": lambda cfg, plant: ellipse_points(cfg.task.n_points or 628),
                "csv": lambda cfg, plant: csv_points(cfg.task.path, plant, cfg.task.space)}


def write_trajectory(path: Path, points, errors, theta, plant, seeds) -> None:
    reached = plant.position(theta)  # [S, P, 3]
    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["seed", "point", "target_x", "target_y", "target_z", "reached_x", "reached_y", "reached_z"]
                     + [f"theta{j + 1}" for j in range(theta.shape[-1])])
        for s, seed in enumerate(seeds):
            for p in range(points.shape[0]):
                out.writerow([seed, p] + [f"{v:.6f}" for v in points[p].tolist()]
                             + [f"{v:.6f}" for v in reached[s, p].tolist()] + [f"{v:.6f}" for v in theta[s, p].tolist()])


def run_trajectory(cfg, learner, uplant, plant, meta, criteria, run_dir: Path):
    """A trajectory task (line, ellipse, csv; task.laps times) with every criterion and seed in one
    pass (vmc_torch.tracking): -> (report {criterion: block}, extra results.json keys).  Writes
    trajectory_<task>_<criterion>.csv and, with cfg.figures, figures/."""
    from dataclasses import asdict

    from .tracking import TrackOptions, is_closed, track_path, trajectory_report

    name = cfg.task.name
    targets = TRAJECTORIES[name](cfg, plant).to(device=plant.device)
    if name == "csv" and cfg.task.space == "image":
        u_one = targets.to(plant.dtype)
        x_one = plant.triangulate(u_one, iters=30).to(plant.dtype)  # for the Cartesian error and the CSV
    else:
        x_one = targets.to(plant.dtype)
        u_one = plant.project(x_one)
    closed = name == "ellipse" or (name == "csv" and is_closed(x_one))
    laps = int(cfg.task.laps)
    t = {k: v for k, v in OmegaConf.to_container(cfg.tracking).items() if v is not None}
    t["mode"] = t.get("mode") or ("track" if learner.name == "sc" else "reach")
    opts = TrackOptions(neighbourhood=bool(cfg.neighbourhood), sigma=float(cfg.sigma), **t)
    out = track_path(learner, uplant, u_one.repeat(laps, 1), x_one.repeat(laps, 1), criteria, cfg.fine_steps,
                     cfg.online, opts, closed=closed)
    report = {}
    points = x_one.repeat(laps, 1).cpu()
    for c, (errors, theta, extra) in out.items():
        report[c] = trajectory_report(errors, theta, extra, cfg.report_step, x_one.cpu(), laps, closed)
        write_trajectory(run_dir / f"trajectory_{name}_{c}.csv", points, errors, theta.cpu(), plant, meta["seeds"])
    if cfg.figures:
        from . import figures

        fig_dir = run_dir / "figures"
        fig_dir.mkdir(exist_ok=True)
        thetas = {c: th.cpu() for c, (_, th, _) in out.items()}
        reached = {c: plant.position(th.to(plant.device)).cpu() for c, th in thetas.items()}
        figs = {"3d": figures.trajectory_3d(points, reached),  # Figs. 14a / 16a
                "joints": figures.joint_angles(thetas, plant.lower.cpu(), plant.upper.cpu())}  # Figs. 14b / 16b
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(str(run_dir / "tb")) as writer:  # the same figures in TensorBoard
            for tag, fig in figs.items():
                writer.add_figure(f"trajectory/{name}/{tag}", fig, close=False)
        for tag, fig in figs.items():
            figures.save(fig, fig_dir / f"trajectory_{name}_{tag}.png")
    return report, {"tracking": asdict(opts), "laps": laps, "closed": closed}


@entry_point("evaluate")
def main(cfg) -> None:
    validate_evaluate_app(cfg)
    device, dtype, run_dir = start_run(cfg)
    reach = {k: v for k, v in OmegaConf.to_container(cfg.reach).items() if v is not None}
    loaded = pipeline.load(cfg.checkpoint, device, dtype, reach)
    learner, plant, meta = loaded.learner, loaded.plant, loaded.meta
    n_train = loaded.config["data"]["n_train"]
    if meta["step"] < n_train:  # an interrupted run's training state (vmc_torch.resume)
        print(f"note: the network is partly trained: step {meta['step']} of {n_train} "
              "(the checkpoint of an interrupted run)", file=sys.stderr)
    trained_on = plant
    deploy = {"plant": cfg.deploy}
    if cfg.deploy == "imperfect":  # run where it was not trained: the network keeps its own units
        imp = OmegaConf.to_container(cfg.imperfect)
        plant = make_true_plant(plant, generator=torch.Generator().manual_seed(imp.pop("seed")), **imp)
        deploy.update(plant.imperfection, seed=cfg.imperfect.seed)
    if cfg.deploy == "rendered":  # pybullet renders the arm, the LED found in its images (vmc_torch.render)
        from .render import RenderedUnitPlant, deploy_plant, evaluate_isolated_rendered

        plant = deploy_plant(loaded.config, OmegaConf.to_container(cfg.render), device, dtype)
        deploy.update(render=OmegaConf.to_container(cfg.render), led_offset_m=plant.led_offset)
    limiter = learner.limiter if cfg.limiter is None else cfg.limiter
    uplant = UnitPlant(plant, limiter=limiter, generator=torch.Generator(device=device).manual_seed(cfg.seed),
                       normaliser=trained_on.normaliser)
    if cfg.deploy == "rendered":  # a look whose LED is hidden is tracked: its target dropped, never a number
        uplant = RenderedUnitPlant(plant, limiter=limiter, normaliser=trained_on.normaliser)
    criteria = [cfg.criterion] if cfg.criterion else list(loaded.config["eval"]["criteria"])
    name = cfg.task.name
    t0 = time.perf_counter()
    report = {}
    if name == "isolated" and cfg.deploy == "rendered":
        errors, deploy["occlusion"] = evaluate_isolated_rendered(learner, plant, cfg.n_test, criteria, cfg.fine_steps,
                                                                 cfg.seed, cfg.chunk, limiter, trained_on.normaliser)
        report = pipeline.reports(errors, cfg.report_step)
    elif name == "isolated":
        errors = pipeline.evaluate_isolated(learner, plant, cfg.n_test, criteria, cfg.fine_steps, cfg.seed, cfg.chunk,
                                            limiter=limiter, noise_seed=cfg.seed, normaliser=trained_on.normaliser,
                                            workers=cfg.workers, compile=eval_compile(cfg.compile, "compile"),
                                            seeds_per_batch=cfg.seeds_per_batch)
        report = pipeline.reports(errors, cfg.report_step)
    else:
        report, extra_results = run_trajectory(cfg, learner, uplant, plant, meta, criteria, run_dir)
    results = {"model": meta["model"], "n_seeds": meta["n_seeds"], "seeds": meta["seeds"],
               "n_train": n_train, "trained_steps": meta["step"], "partly_trained": meta["step"] < n_train,
               "device": str(device), "checkpoint": str(cfg.checkpoint),
               "plant": meta["plant"], "n_test": cfg.n_test if name == "isolated" else None,
               "online": bool(cfg.online), "neighbourhood": bool(cfg.neighbourhood), "reach": reach, "deploy": deploy,
               "eval_seconds": time.perf_counter() - t0, "tasks": {name: report}}
    if name != "isolated":
        results.update(extra_results)
    if cfg.deploy == "rendered":
        deploy.update(renders=plant.scene.renders, renders_per_second=plant.renders_per_second,
                      looks=plant.looks, looks_unseen_share=plant.unseen_share)
        if name != "isolated":  # a point with an unseen look: out of the statistics (tracking.seen_points)
            deploy["points_dropped_share"] = {c: block["occlusion"]["points_dropped_share"] for c, block in report.items()}
    write_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    print_table(report, run_dir, name, tensorboard=False)


if __name__ == "__main__":
    main()
