"""`python -m vmc_torch.train [model=sc_paper|ksom] [n_seeds=20] [seed=0] [data.n_train=...] ...`

Trains S = n_seeds networks in one pass (seed k uses seed + k), writes into the Hydra run
directory checkpoint.safetensors, results.json, tb/seed_<k>/ (TensorBoard) and figures/, then
evaluates on isolated targets (§5.3.1) for every criterion and 0..eval.fine_steps fine steps.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Dict, List

import torch
from omegaconf import OmegaConf

from . import checkpoint
from .cli import entry_point, resolve_dtype, start_run
from .config import validate_train_app
from .lattice import Lattice, Schedules
from .learners import UnitPlant, get_learner
from .metrics import criteria_distance, criterion_report
from .plant import Plant
from .tasks import isolated_targets, run_isolated


def build_plant(cfg, device, dtype) -> Plant:
    return Plant.from_config(OmegaConf.to_container(cfg.robot), OmegaConf.to_container(cfg.camera),
                             OmegaConf.to_container(cfg.plant), device=device, dtype=dtype)


def build_learner(model_cfg, n_seeds: int, n_train: int, n_joints: int, device, dtype):
    """The learner a `model` config names, from plain values."""
    m = model_cfg
    cls = get_learner(m.name)
    schedules = Schedules({k: list(m[k]) for k in ("eta_w", "eta_t", "eta_a", "sigma")}, n_train, m.schedule)
    lattice = Lattice(list(m.lattice), device=device, dtype=dtype)
    kwargs = dict(n_joints=n_joints, a_init_scale=m.a_init_scale, device=device, dtype=dtype)
    if m.name != "ksom":
        kwargs.update(K=m.K, sigma_sub=m.sigma_sub, capacity=m.capacity, a_init=m.a_init)
    if m.name == "sc":
        kwargs.update(anchor=m.anchor, jacobian=m.jacobian, forget=m.forget, ridge=m.ridge, explore=m.explore,
                      min_moves=m.min_moves, backtracks=m.backtracks, limit_aware=m.limit_aware,
                      max_cond_ratio=m.max_cond_ratio, broyden=m.broyden, anchor_radius=m.anchor_radius,
                      online_anchor_eta=m.online_anchor_eta, online_anchor_sigma=m.online_anchor_sigma,
                      restarts=m.restarts, stall_ratio=m.stall_ratio, stall_px=m.stall_px,
                      probe=m.probe, probe_step=m.probe_step)
    return cls(lattice, n_seeds, schedules, **kwargs)


def seed_generators(seeds: List[int], device, stream: int) -> List[torch.Generator]:
    """One generator per network: stream 0 = initial conditions, 1 = training data, 2 = the
    learner's own random streams (exploration), 3 = sensor noise (one for the batch)."""
    return [torch.Generator(device=device).manual_seed(4 * s + stream) for s in seeds]


def make_training_data(plant: Plant, seeds: List[int], n_train: int, device):
    """Each seed's own data stream (§4.2 step 2): theta [S, N, 6] rad, x [S, N, 3] m, u [S, N, 4] px."""
    parts = [plant.sample_workspace(n_train, generator=g) for g in seed_generators(seeds, device, 1)]
    return tuple(torch.stack([p[i] for p in parts]) for i in range(3))


def evaluate_isolated(learner, plant: Plant, cfg, device) -> Dict:
    g = torch.Generator(device=device).manual_seed(cfg.eval.seed)
    targets = isolated_targets(plant, cfg.eval.n_test, g)
    uplant = UnitPlant(plant, limiter=cfg.model.limiter)
    errors = run_isolated(learner, uplant, targets, list(cfg.eval.criteria), cfg.eval.fine_steps, cfg.eval.chunk)
    return {c: criterion_report(e, cfg.eval.report_step) for c, e in errors.items()}, errors


def print_table(report: Dict, run_dir: Path, task: str = "isolated", tensorboard: bool = True) -> None:
    crits = list(report)
    steps = len(report[crits[0]]["cartesian_mm_by_step"])
    head = "criterion | " + " | ".join(["coarse"] + [f"fine {k}" for k in range(1, steps)])
    print(f"\n{task}: mean Cartesian error (mm) per step, over targets and seeds:")
    print(head)
    for c in crits:
        print(f"{c:9} | " + " | ".join(f"{v:8.2f}" for v in report[c]["cartesian_mm_by_step"]))
    print(f"\nrun directory: {run_dir}")
    if tensorboard:
        print(f"TensorBoard:   tensorboard --logdir {run_dir / 'tb'}")


def shard_seeds(seeds: List[int], workers: int, device) -> List[List[int]]:
    """The seeds each training process takes: all in one pass, or on a CPU with more than 2 seeds
    one contiguous shard per core (`workers`, 0 = auto; a torch step on small tensors uses one core)."""
    import os

    S = len(seeds)
    n = workers or (min(os.cpu_count() or 1, S) if S > 2 else 1)
    n = 1 if device.type != "cpu" else min(n, S)
    size = -(-S // n)
    return [seeds[i:i + size] for i in range(0, S, size)]


def train_seeds(cfg, seeds: List[int], device, dtype, logger, progress: bool):
    """Generate the data of `seeds` and train their networks in one pass (per-seed TensorBoard
    scalars through `logger`) -> (learner, plant, data_seconds, train_seconds)."""
    plant = build_plant(cfg, device, dtype)
    t0 = time.perf_counter()
    theta, x, u = make_training_data(plant, seeds, cfg.data.n_train, device)
    data_seconds = time.perf_counter() - t0
    learner = build_learner(cfg.model, len(seeds), cfg.data.n_train, plant.n_joints, device, dtype)
    learner.init_state(seed_generators(seeds, device, 0))
    norm = plant.normaliser
    uplant = UnitPlant(plant, limiter=cfg.model.limiter, generator=seed_generators([cfg.seed], device, 3)[0])
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.data.n_train, desc=f"train {cfg.model.name} x{cfg.n_seeds}", unit="step", mininterval=1.0)
    t0 = time.perf_counter()
    per_seed = [learner.draw_streams(cfg.data.n_train, g) for g in seed_generators(seeds, device, 2)]
    streams = {k: torch.stack([p[k] for p in per_seed]) for k in (per_seed[0] if per_seed else {})}
    learner.fit(norm.u_to_unit(u), norm.theta_to_unit(theta), uplant, x_train=x, streams=streams,
                on_log=lambda t, means: logger.train_scalars(t, means, learner), log_every=cfg.log.every,
                progress=bar)
    if device.type == "cuda":
        torch.cuda.synchronize()
    train_seconds = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    return learner, plant, data_seconds, train_seconds


def _train_shard(cfg_dict, seeds, run_dir, progress):
    """A worker process: one shard of the seeds, one torch thread -> (state on the CPU, moves, data s)."""
    from .tb import RunLogger

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    cfg = OmegaConf.create(cfg_dict)
    logger = RunLogger(Path(run_dir), seeds, cfg, enabled=cfg.log.tensorboard)
    learner, _, data_seconds, _ = train_seeds(cfg, seeds, torch.device("cpu"), resolve_dtype(cfg.dtype), logger, progress)
    logger.close()
    return learner.state_dict(), learner.moves_per_sample, data_seconds


def train_sharded(cfg, shards: List[List[int]], device, dtype, run_dir: Path):
    """Train each shard in its own process (fork: nothing is re-imported) and join the networks
    along the seed axis (padded banks grown to the largest capacity) -> (learner, plant, data s)."""
    import multiprocessing

    cfg_dict = OmegaConf.to_container(cfg, resolve=True)
    with multiprocessing.get_context("fork").Pool(len(shards)) as pool:
        parts = pool.starmap(_train_shard, [(cfg_dict, sh, str(run_dir), cfg.log.progress and i == 0)
                                            for i, sh in enumerate(shards)])
    plant = build_plant(cfg, device, dtype)
    learners = []
    for sh, (state, _, _) in zip(shards, parts):
        learners.append(build_learner(cfg.model, len(sh), cfg.data.n_train, plant.n_joints, device, dtype))
        learners[-1].load_state_dict(state)
    if hasattr(learners[0], "grow"):  # padded banks: every shard to the largest capacity
        capacity = max(lr.capacity for lr in learners)
        for lr in learners:
            lr.grow(capacity)
    states = [lr.state for lr in learners]
    learner = build_learner(cfg.model, cfg.n_seeds, cfg.data.n_train, plant.n_joints, device, dtype)
    learner.load_state_dict({k: torch.cat([s[k] for s in states]) for k in states[0]})
    learner.moves_per_sample = torch.cat([p[1] for p in parts]).to(device)
    return learner, plant, max(p[2] for p in parts)


@entry_point("train")
def main(cfg) -> None:
    validate_train_app(cfg)
    device, dtype, run_dir = start_run(cfg, cfg.n_seeds)
    from .tb import RunLogger

    seeds = [cfg.seed + k for k in range(cfg.n_seeds)]
    shards = shard_seeds(seeds, cfg.workers, device)
    if len(shards) == 1:
        logger = RunLogger(run_dir, seeds, cfg, enabled=cfg.log.tensorboard)
        learner, plant, data_seconds, train_seconds = train_seeds(cfg, seeds, device, dtype, logger, cfg.log.progress)
    else:
        t0 = time.perf_counter()  # the whole pool: start, data, training, joining
        learner, plant, data_seconds = train_sharded(cfg, shards, device, dtype, run_dir)
        train_seconds = time.perf_counter() - t0 - data_seconds
        logger = RunLogger(run_dir, seeds, cfg, enabled=cfg.log.tensorboard)  # the workers' scalars are there
    meta = {"model": cfg.model.name, "lattice": list(cfg.model.lattice), "n_seeds": cfg.n_seeds,
            "seeds": seeds, "step": cfg.data.n_train, "plant": checkpoint.plant_fingerprint(plant),
            "config": OmegaConf.to_container(cfg, resolve=True)}
    checkpoint.save(run_dir / "checkpoint.safetensors", learner.state_dict(), meta)

    t0 = time.perf_counter()
    report, errors = evaluate_isolated(learner, plant, cfg, device)
    eval_seconds = time.perf_counter() - t0

    results = {"model": cfg.model.name, "n_seeds": cfg.n_seeds, "seeds": seeds, "n_train": cfg.data.n_train,
               "n_test": cfg.eval.n_test, "device": str(device), "dtype": cfg.dtype,
               "train_seconds": train_seconds, "data_seconds": data_seconds, "eval_seconds": eval_seconds,
               "mm_per_px": plant.rig.mm_per_px((plant.box_lo + plant.box_hi) / 2),
               # what the learner cost a real robot: plant observations (moves) per training sample
               "robot_moves_per_sample": float(learner.moves_per_sample.mean())}
    if hasattr(learner, "subcluster_counts"):
        counts = learner.subcluster_counts().to(torch.float64)
        live = counts[counts > 0]
        results["subclusters"] = {"min": int(live.min()), "median": float(live.median()),
                                  "max": int(live.max()), "mean": float(live.mean()),
                                  "dead_neurons": float((counts == 0).to(torch.float64).mean())}
    if cfg.model.name == "ksom":
        results["criteria_note"] = "the standard SOM keeps one answer per target: every criterion gives the same"
    results["criteria_joint_distance"] = criteria_distance(errors)  # normalised joint units
    results["tasks"] = {"isolated": report}
    (run_dir / "results.json").write_text(json.dumps(results, indent=2))
    logger.final(learner, report, errors, plant, results)
    print_table(report, run_dir, tensorboard=cfg.log.tensorboard)


if __name__ == "__main__":
    main()
