"""`python -m vmc_torch.train [model=sc|sc_paper|ksom] [n_seeds=20] [seed=0] [data.n_train=...] ...`

Trains S = n_seeds networks in one pass (seed k uses seed + k), writes into the Hydra run
directory checkpoint.safetensors, results.json, tb/seed_<k>/ (TensorBoard) and figures/, then
evaluates on isolated targets (§5.3.1) for every criterion and 0..eval.fine_steps fine steps.
A thin shell: the work is vmc_torch.pipeline's.

Ctrl-C (SIGINT), SIGTERM or a submitit job's preemption signal end a run after the step it is
in: each batch of seeds saves its training state in train_state/ (as it does every
checkpoint.every_steps steps / checkpoint.every_minutes minutes), one line says where, and
`resume=<run dir>` with the same overrides continues to the network an uninterrupted run gives
(vmc_torch.resume).  A run started in a directory that holds its own state (a requeued job)
continues from it.
"""
from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path
from typing import Dict

import torch
from omegaconf import OmegaConf

from . import checkpoint, pipeline, resume
from .cli import entry_point, print_table, start_run
from .config import eval_compile, validate_train_app
from .errors import CheckpointError, ConfigError
from .metrics import criteria_distance


def hparams(model: Dict, n_train: int) -> Dict:
    """TensorBoard hparams of a run: the model's scalar options (lists as 'a x b' text)."""
    out = {"n_train": n_train}
    for k, v in model.items():
        out[k] = "x".join(map(str, v)) if isinstance(v, (list, tuple)) else v
    return out


def source_dir(cfg, run_dir: Path) -> Path:
    """The directory a run continues from: resume=DIR, else its own run directory."""
    return Path(cfg.resume) if cfg.resume else run_dir


@entry_point("train")
def main(cfg) -> None:
    validate_train_app(cfg)
    device, dtype, run_dir = start_run(cfg, cfg.n_seeds)
    with resume.SignalGuard(resume.new_flag()) as guard:
        try:
            train_and_evaluate(cfg, device, dtype, run_dir, guard)
        except resume.Interrupted as stop:
            print(interrupt_line(stop, cfg, source_dir(cfg, run_dir)), file=sys.stderr, flush=True)
            if guard.preempted:
                guard.hand_over()  # submitit: requeue this job, which then continues from the state saved
            sys.exit(128 + stop.signum)


def interrupt_line(stop: resume.Interrupted, cfg, source: Path) -> str:
    """One line: where the run stopped, the checkpoint of that point, the command that continues."""
    from hydra.core.hydra_config import HydraConfig

    overrides = [o for o in HydraConfig.get().overrides.task if not o.startswith("resume=")]
    again = f"continue with: python -m vmc_torch.train {' '.join(overrides + [f'resume={source}'])}"
    final = source / "checkpoint.safetensors"
    states = resume.saved_states(source / resume.STATE_DIR)
    if final.is_file() and not states:
        return f"interrupted ({stop.name}) after training; checkpoint: {final}; {again}"
    if not states:
        return f"interrupted ({stop.name}) before the first checkpoint: nothing saved to continue from"
    n = states[0]["n_train"]
    if len(states) == 1:
        s = states[0]
        return f"interrupted ({stop.name}) at step {s['step']} of {n}; checkpoint: {s['path']}; {again}"
    at = ", ".join(f"{s['step']} (seeds {s['seeds'][0]}-{s['seeds'][-1]})" for s in states)
    return f"interrupted ({stop.name}) at steps {at} of {n}; checkpoints: {source / resume.STATE_DIR}; {again}"


def finished_training(path: Path, meta: Dict, n_train: int, device, dtype):
    """An earlier invocation's complete checkpoint of this run (interrupted while evaluating) ->
    (pipeline.Loaded, its training block); None where there is none."""
    if not path.is_file():
        return None
    try:
        _, saved = checkpoint.load(path)
    except CheckpointError:
        return None
    if saved.get("step") != n_train or "training" not in saved:
        return None
    resume.check_same_run(saved, meta, path)
    return pipeline.load(path, device, dtype), saved["training"]


def train_and_evaluate(cfg, device, dtype, run_dir: Path, guard: resume.SignalGuard) -> None:
    config = OmegaConf.to_container(cfg, resolve=True)
    if cfg.plant.kind == "rendered":  # pybullet renders every look: a host loop of its own (vmc_torch.render)
        return train_rendered_plant(cfg, config, device, dtype, run_dir)
    model = config["model"]
    plant = pipeline.make_plant(config["robot"], config["camera"], config["plant"], device=device, dtype=dtype)
    seeds = [cfg.seed + k for k in range(cfg.n_seeds)]
    source = source_dir(cfg, run_dir)
    ck = cfg.checkpoint
    checkpoints = resume.Checkpoints(source / resume.STATE_DIR, ck.every_steps, ck.every_minutes,
                                     pipeline.checkpoint_meta(model, plant, config), guard.flag, cfg.log.every,
                                     cfg.n_seeds)
    done = finished_training(source / "checkpoint.safetensors", checkpoints.meta, cfg.data.n_train, device, dtype)
    if cfg.resume and done is None and not resume.saved_states(checkpoints.directory):
        raise ConfigError(f"resume={cfg.resume!r} holds no checkpoint of a training run "
                          f"(no {resume.STATE_DIR}/seeds_*.safetensors nor a finished checkpoint.safetensors)")
    for folder in (run_dir, source, checkpoints.directory):  # what a killed writer left
        if folder.is_dir():
            checkpoint.remove_stale_temps(folder)
    if done is not None:  # trained already: evaluate the saved network
        (loaded, training) = done
        learner = loaded.learner
        learner.robot_moves_per_sample = torch.tensor(training.pop("robot_moves_per_sample"), dtype=learner.dtype)
        run = pipeline.Trained(learner, plant, **training)
    else:
        states = resume.saved_states(checkpoints.directory)
        if states:  # what the user (or a requeued job's log) should see
            at = ", ".join(str(s["step"]) for s in states)
            print(f"continuing from step {at} of {cfg.data.n_train} ({checkpoints.directory})", file=sys.stderr)
        with guard.training():
            run = pipeline.train(plant, model, seeds, cfg.data.n_train, noise_seed=cfg.seed, workers=cfg.workers,
                                 log_dir=run_dir if cfg.log.tensorboard else None, log_every=cfg.log.every,
                                 progress=cfg.log.progress, compile=cfg.compile, steps_per_call=cfg.steps_per_call,
                                 checkpoints=checkpoints, seeds_per_batch=cfg.seeds_per_batch)
        learner = run.learner
        training = {"data_seconds": run.data_seconds, "train_seconds": run.train_seconds,
                    "compile_seconds": run.compile_seconds, "compiled": run.compiled,
                    "batches": run.batches, "workers": run.workers,
                    "robot_moves_per_sample": learner.robot_moves_per_sample.tolist()}
        pipeline.save(run_dir / "checkpoint.safetensors", learner, plant, seeds, config, extra={"training": training})
        shutil.rmtree(checkpoints.directory, ignore_errors=True)  # the checkpoint above holds the network

    t0 = time.perf_counter()
    ev = cfg.eval
    errors = pipeline.evaluate_isolated(learner, plant, ev.n_test, list(ev.criteria), ev.fine_steps, ev.seed, ev.chunk,
                                        workers=cfg.workers, compile=eval_compile(ev.compile, "eval.compile"),
                                        seeds_per_batch=cfg.seeds_per_batch)
    report = pipeline.reports(errors, ev.report_step)
    eval_seconds = time.perf_counter() - t0

    results = {"model": learner.name, "n_seeds": cfg.n_seeds, "seeds": seeds, "n_train": cfg.data.n_train,
               "n_test": ev.n_test, "device": str(device), "dtype": cfg.dtype,
               "plant": checkpoint.plant_fingerprint(plant),
               "train_seconds": run.train_seconds, "data_seconds": run.data_seconds, "eval_seconds": eval_seconds,
               "compile": run.compiled, "compile_seconds": run.compile_seconds,
               "mm_per_px": plant.rig.mm_per_px((plant.box_lo + plant.box_hi) / 2),
               # what the learner cost a real robot: plant observations (moves) per training sample
               "robot_moves_per_sample": float(learner.robot_moves_per_sample.mean()),
               "provenance": pipeline.provenance(run, cfg.compile)}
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
    checkpoint.write_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    from .tb import RunLogger

    logger = RunLogger(run_dir, seeds, enabled=cfg.log.tensorboard)  # appends to the training events
    logger.final(learner, report, errors, hparams(model, cfg.data.n_train), figures_on=cfg.log.figures)
    print_table(report, run_dir, tensorboard=cfg.log.tensorboard)


def train_rendered_plant(cfg, config, device, dtype, run_dir: Path) -> None:
    """plant=rendered: every look rendered by pybullet (vmc_torch.render), its cost printed before
    training; the steps run eagerly on the host loop, a step that used an unseen look is undone
    for its seed, the evaluation drops targets with an unseen look. No training-state
    checkpoints (resume= does not apply)."""
    from .render import evaluate_isolated_rendered, train_on_rendered

    ev = cfg.eval
    seeds = [cfg.seed + k for k in range(cfg.n_seeds)]
    plant, run, rendered = train_on_rendered(config["robot"], config["camera"], config["plant"], config["model"],
                                             seeds, cfg.data.n_train, ev.n_test,
                                             len(ev.criteria) * (1 + ev.fine_steps), device, dtype, cfg.log.progress)
    learner = run.learner
    pipeline.save(run_dir / "checkpoint.safetensors", learner, plant, seeds, config)
    t0 = time.perf_counter()
    errors, rendered["occlusion"] = evaluate_isolated_rendered(learner, plant, ev.n_test, list(ev.criteria),
                                                               ev.fine_steps, ev.seed, ev.chunk)
    report = pipeline.reports(errors, ev.report_step)
    rendered.update(renders=plant.scene.renders, render_seconds=plant.scene.render_seconds,
                    renders_per_second=plant.renders_per_second)
    results = {"model": learner.name, "n_seeds": cfg.n_seeds, "seeds": seeds, "n_train": cfg.data.n_train,
               "n_test": ev.n_test, "device": str(device), "dtype": cfg.dtype,
               "plant": checkpoint.plant_fingerprint(plant), "train_seconds": run.train_seconds,
               "data_seconds": run.data_seconds, "eval_seconds": time.perf_counter() - t0, "compile": False,
               "robot_moves_per_sample": float(learner.robot_moves_per_sample.mean()),
               "rendered": rendered, "tasks": {"isolated": report}}
    checkpoint.write_atomic(run_dir / "results.json", json.dumps(results, indent=2))
    print_table(report, run_dir, tensorboard=False)


if __name__ == "__main__":
    main()
