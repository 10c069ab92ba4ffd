"""`python -m vmc_torch.train [model=sc|sc_paper|ksom] [n_seeds=20] [seed=0] [data.n_train=...] ...`

Trains S = n_seeds networks in one pass (seed k uses seed + k), writes into the Hydra run
directory checkpoint.safetensors, results.json, tb/seed_<k>/ (TensorBoard) and figures/, then
evaluates on isolated targets (§5.3.1) for every criterion and 0..eval.fine_steps fine steps.
A thin shell: the work is vmc_torch.pipeline's.
"""
from __future__ import annotations

if __name__ == "__main__":  # first, before torch: glibc reads its tunables only at start-up
    from .malloc import restart_tuned

    restart_tuned()

import json
import time
from typing import Dict

import torch
from omegaconf import OmegaConf

from . import checkpoint, pipeline
from .cli import entry_point, print_table, start_run
from .config import eval_compile, validate_train_app
from .metrics import criteria_distance


def hparams(model: Dict, n_train: int) -> Dict:
    """TensorBoard hparams of a run: the model's scalar options (lists as 'a x b' text)."""
    out = {"n_train": n_train}
    for k, v in model.items():
        out[k] = "x".join(map(str, v)) if isinstance(v, (list, tuple)) else v
    return out


@entry_point("train")
def main(cfg) -> None:
    validate_train_app(cfg)
    device, dtype, run_dir = start_run(cfg, cfg.n_seeds)
    config = OmegaConf.to_container(cfg, resolve=True)
    model = config["model"]
    plant = pipeline.make_plant(config["robot"], config["camera"], config["plant"], device=device, dtype=dtype)
    seeds = [cfg.seed + k for k in range(cfg.n_seeds)]
    run = pipeline.train(plant, model, seeds, cfg.data.n_train, noise_seed=cfg.seed, workers=cfg.workers,
                         log_dir=run_dir if cfg.log.tensorboard else None, log_every=cfg.log.every,
                         progress=cfg.log.progress, compile=cfg.compile, steps_per_call=cfg.steps_per_call)
    learner = run.learner
    pipeline.save(run_dir / "checkpoint.safetensors", learner, plant, seeds, config)

    t0 = time.perf_counter()
    ev = cfg.eval
    errors = pipeline.evaluate_isolated(learner, plant, ev.n_test, list(ev.criteria), ev.fine_steps, ev.seed, ev.chunk,
                                        workers=cfg.workers, compile=eval_compile(ev.compile, "eval.compile"))
    report = pipeline.reports(errors, ev.report_step)
    eval_seconds = time.perf_counter() - t0

    results = {"model": learner.name, "n_seeds": cfg.n_seeds, "seeds": seeds, "n_train": cfg.data.n_train,
               "n_test": ev.n_test, "device": str(device), "dtype": cfg.dtype,
               "plant": checkpoint.plant_fingerprint(plant),
               "train_seconds": run.train_seconds, "data_seconds": run.data_seconds, "eval_seconds": eval_seconds,
               "compile": run.compiled, "compile_seconds": run.compile_seconds,
               "mm_per_px": plant.rig.mm_per_px((plant.box_lo + plant.box_hi) / 2),
               # what the learner cost a real robot: plant observations (moves) per training sample
               "robot_moves_per_sample": float(learner.robot_moves_per_sample.mean())}
    if hasattr(learner, "subcluster_counts"):
        counts = learner.subcluster_counts().to(torch.float64)
        live = counts[counts > 0]
        results["subclusters"] = {"min": int(live.min()), "median": float(live.median()),
                                  "max": int(live.max()), "mean": float(live.mean()),
                                  "dead_neurons": float((counts == 0).to(torch.float64).mean())}
    if learner.name == "ksom":
        results["criteria_note"] = "the standard SOM keeps one answer per target: every criterion gives the same"
    if learner.name == "ibvs":
        results["criteria_note"] = "model-based IK: la starts from the current configuration, ma from zero with a null-space pull; mc is la"
    results["criteria_joint_distance"] = criteria_distance(errors)  # normalised joint units
    results["tasks"] = {"isolated": report}
    (run_dir / "results.json").write_text(json.dumps(results, indent=2))
    from .tb import RunLogger

    logger = RunLogger(run_dir, seeds, enabled=cfg.log.tensorboard)  # appends to the training events
    logger.final(learner, report, errors, hparams(model, cfg.data.n_train), figures_on=cfg.log.figures)
    print_table(report, run_dir, tensorboard=cfg.log.tensorboard)


if __name__ == "__main__":
    main()
