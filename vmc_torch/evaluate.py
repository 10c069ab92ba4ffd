"""`python -m vmc_torch.evaluate checkpoint=PATH task=isolated|line|ellipse|csv [criterion=la|ma|mc]
[fine_steps=INT] [online=true|false] [neighbourhood=true|false] [task.path=FILE.csv]
[reach.<option>=VALUE]` (sc's test-time options, e.g. reach.probe=0; see config.ReachConf)

Loads a checkpoint (the plant and learner are rebuilt from the config stored in it), runs the
task, writes results.json (DESIGN.md schema) and, for trajectories, trajectory_<task>_<crit>.csv.
"""
from __future__ import annotations

import csv
import json
import time
from pathlib import Path
from typing import Dict, Optional

import torch
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from . import checkpoint
from .cli import entry_point, start_run
from .config import TrainApp, validate_evaluate_app
from .errors import CheckpointError, ConfigError
from .learners import UnitPlant
from .metrics import concat_targets, criterion_report, reach_errors
from .tasks import csv_points, ellipse_points, isolated_targets, line_points, run_isolated
from .train import build_learner, build_plant, print_table

TRAJECTORIES = {"line": lambda cfg, plant: line_points(cfg.task.n_points or 600),
                "ellipse": lambda cfg, plant: ellipse_points(cfg.task.n_points or 628),
                "csv": lambda cfg, plant: csv_points(cfg.task.path, plant, cfg.task.space)}


def load_learner(path: str, device, dtype, reach: Optional[Dict] = None):
    """The learner, plant and training config of a checkpoint; `reach` {option: value} changes
    sc's test-time options (ReachConf) from what it was trained with."""
    tensors, meta = checkpoint.load(path)
    try:
        # onto the schema, so a checkpoint from before a new option gets that option's default
        train_cfg = OmegaConf.merge(OmegaConf.structured(TrainApp), meta["config"])
        if reach:
            if train_cfg.model.name != "sc":
                raise ConfigError(f"reach.{next(iter(reach))} is a test-time option of model=sc; "
                                  f"this checkpoint is model={train_cfg.model.name}")
            train_cfg.model = OmegaConf.merge(train_cfg.model, reach)
        plant = build_plant(train_cfg, device, dtype)
        learner = build_learner(train_cfg.model, meta["n_seeds"], train_cfg.data.n_train, plant.n_joints, device, dtype)
    except (KeyError, TypeError, ValueError, OmegaConfBaseException) as err:
        if isinstance(err, CheckpointError) or type(err).__module__.startswith("vmc_torch"):
            raise
        raise CheckpointError(f"checkpoint {path!r} has a config this version cannot read ({err})") from None
    checkpoint.check_compatible(meta, fingerprint=checkpoint.plant_fingerprint(plant), path=path)
    learner.load_state_dict(tensors)
    return learner, plant, train_cfg, meta


def track(learner, uplant, points, criterion, fine_steps: int, online: bool, neighbourhood: bool, sigma: float):
    """Follow the points [P, 3] m in order (§5.3.2-5.3.3): each query starts where the arm was left
    (lazy arm) — the first from the zero configuration — with optional online learning.
    -> (reach_errors dict of [k+1, S, P], final theta [S, P, 6] rad)."""
    plant, norm = uplant.plant, uplant.norm
    S = learner.n_seeds
    x = points.to(device=plant.device, dtype=plant.dtype)
    u_px = plant.project(x)
    u_all = norm.u_to_unit(u_px)
    theta_c = norm.theta_to_unit(torch.zeros(S, 1, plant.n_joints, device=plant.device, dtype=plant.dtype))
    query = None
    if neighbourhood and hasattr(learner, "query_neighbourhood"):
        query = lambda uu, crit, tc: learner.query_neighbourhood(uu, crit, tc, sigma=sigma)
    parts, finals = [], []
    for p in range(x.shape[0]):  # a trajectory is sequential: each point starts from the last
        u = u_all[p].expand(S, 1, -1)
        result = learner.reach(u, uplant, criterion, theta_c, fine_steps, query=query)
        if online:
            learner.adapt(u, result, uplant, criterion, theta_c)
        parts.append(reach_errors(result, x[p:p + 1], u_px[p:p + 1], norm.u_half))
        theta_c = result.theta[-1]
        finals.append(theta_c)
    errors = concat_targets(parts)
    return errors, norm.theta_from_unit(torch.cat(finals, dim=1))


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


def run_trajectory(cfg, learner, uplant, plant, train_cfg, meta, criteria, run_dir: Path):
    """A trajectory task (line, ellipse, csv; task.laps times) with every criterion and seed in one
    pass (vmc_torch.tracking): -> (report {criterion: block}, extra results.json keys).  Writes
    trajectory_<task>_<criterion>.csv and, with cfg.figures, figures/."""
    from dataclasses import asdict

    from .tracking import TrackOptions, is_closed, track_path, trajectory_report, triangulate

    name = cfg.task.name
    targets = TRAJECTORIES[name](cfg, plant).to(device=plant.device)
    if name == "csv" and cfg.task.space == "image":
        u_one = targets.to(plant.dtype)
        x_one = triangulate(plant, u_one).to(plant.dtype)  # for the Cartesian error and the CSV
    else:
        x_one = targets.to(plant.dtype)
        u_one = plant.project(x_one)
    closed = name == "ellipse" or (name == "csv" and is_closed(x_one))
    laps = int(cfg.task.laps)
    t = {k: v for k, v in OmegaConf.to_container(cfg.tracking).items() if v is not None}
    t["mode"] = t.get("mode") or ("track" if train_cfg.model.name == "sc" else "reach")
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
        figures.save(figures.trajectory_3d(points, reached), fig_dir / f"trajectory_{name}_3d.png")
        figures.save(figures.joint_angles(thetas, plant.lower.cpu(), plant.upper.cpu()), fig_dir / f"trajectory_{name}_joints.png")
    return report, {"tracking": asdict(opts), "laps": laps, "closed": closed}


@entry_point("evaluate")
def main(cfg) -> None:
    validate_evaluate_app(cfg)
    device, dtype, run_dir = start_run(cfg)
    reach = {k: v for k, v in OmegaConf.to_container(cfg.reach).items() if v is not None}
    learner, plant, train_cfg, meta = load_learner(cfg.checkpoint, device, dtype, reach)
    limiter = train_cfg.model.limiter if cfg.limiter is None else cfg.limiter
    uplant = UnitPlant(plant, limiter=limiter, generator=torch.Generator(device=device).manual_seed(cfg.seed))
    criteria = [cfg.criterion] if cfg.criterion else list(train_cfg.eval.criteria)
    name = cfg.task.name
    t0 = time.perf_counter()
    report = {}
    if name == "isolated":
        g = torch.Generator(device=device).manual_seed(cfg.seed)
        targets = isolated_targets(plant, cfg.n_test, g)
        errors = run_isolated(learner, uplant, targets, criteria, cfg.fine_steps, cfg.chunk)
        report = {c: criterion_report(e, cfg.report_step) for c, e in errors.items()}
    else:
        report, extra_results = run_trajectory(cfg, learner, uplant, plant, train_cfg, meta, criteria, run_dir)
    results = {"model": meta["model"], "n_seeds": meta["n_seeds"], "seeds": meta["seeds"],
               "n_train": meta["step"], "device": str(device), "checkpoint": str(cfg.checkpoint),
               "online": bool(cfg.online), "neighbourhood": bool(cfg.neighbourhood), "reach": reach,
               "eval_seconds": time.perf_counter() - t0, "tasks": {name: report}}
    if name != "isolated":
        results.update(extra_results)
    (run_dir / "results.json").write_text(json.dumps(results, indent=2))
    print_table(report, run_dir, name, tensorboard=False)


if __name__ == "__main__":
    main()
