"""Runs that survive an interruption (vmc_torch.resume): a run stopped at a random step and resumed
ends with the uninterrupted run's tensors bit for bit; files are written atomically; SIGINT ends
the command line in one line; a kill -9 leaves every file absent or complete."""
from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from vmc_torch import checkpoint, config, pipeline, resume  # noqa: F401  (config registers the schemas)
from vmc_torch.errors import CheckpointError
from vmc_torch.paths import conf_dir

N, LOG = 240, 40


class SignalAfter:
    """A stop flag that reads 0 for the first k - 1 reads and SIGINT from the k-th on: the stopper
    reads it once a step, so the run is "interrupted" right after step k."""

    def __init__(self, k: int):
        self.k, self.reads = k, 0

    @property
    def value(self):
        self.reads += 1
        return int(signal.SIGINT) if self.reads >= self.k else 0


def run_config(model: str):
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"model={model}", "model.lattice=[3,3,3]",
                                                       f"data.n_train={N}"])
    return OmegaConf.to_container(cfg, resolve=True)


def train(config, seeds, checkpoints=None, workers=1, seeds_per_batch=0):
    plant = pipeline.make_plant(config["robot"], config["camera"], config["plant"])
    return pipeline.train(plant, config["model"], seeds, N, workers=workers, log_every=LOG, compile="false",
                          checkpoints=checkpoints, seeds_per_batch=seeds_per_batch), plant


def assert_same_network(a, b):
    assert a.learner.state.keys() == b.learner.state.keys()
    for k in a.learner.state:
        assert torch.equal(a.learner.state[k], b.learner.state[k]), k
    assert torch.equal(a.learner.robot_moves_per_sample, b.learner.robot_moves_per_sample)


@pytest.mark.parametrize("model, n_seeds, workers", [("sc", 2, 1), ("sc", 8, 1), ("sc_paper", 2, 1),
                                                     ("ksom", 2, 1), ("ksom", 4, 2)])
def test_interrupt_at_a_random_step_then_resume_gives_the_same_network(tmp_path, model, n_seeds, workers):
    """sc with 8 seeds looks ahead (its steps pack the winners' slots), ksom 4 seeds in 2 batches
    of 2 in 2 worker processes: each batch stops at step k, saves, and the resumed run
    (checkpointing every 80 steps on the way) ends with the uninterrupted run's tensors and robot
    moves, bit for bit."""
    config = run_config(model)
    seeds = list(range(n_seeds))
    per_batch = 2 if workers > 1 else 0
    ref, plant = train(config, seeds, seeds_per_batch=per_batch)
    k = random.Random(f"{model}{n_seeds}").randrange(1, N)  # a step that is no log point (LOG = 40) in most draws
    meta = pipeline.checkpoint_meta(config["model"], plant, config)
    stopped = resume.Checkpoints(tmp_path, 0, 0, meta, SignalAfter(k), LOG, n_seeds)
    with pytest.raises(resume.Interrupted):
        train(config, seeds, stopped, workers, per_batch)
    states = resume.saved_states(tmp_path)
    assert [s["step"] for s in states] == [k] * workers and sum(len(s["seeds"]) for s in states) == n_seeds
    resumed, _ = train(config, seeds, resume.Checkpoints(tmp_path, 2 * LOG, 0, meta, resume.new_flag(), LOG, n_seeds),
                       workers, per_batch)
    assert_same_network(ref, resumed)


def test_batches_one_after_another_keep_the_finished_ones_work(tmp_path):
    """4 seeds in 2 batches run in this process: the first finishes and saves its state at N, the
    second is stopped near step k; the resume trains only the second, to the same networks."""
    config = run_config("ksom")
    seeds = [0, 1, 2, 3]
    ref, plant = train(config, seeds, seeds_per_batch=2)
    meta = pipeline.checkpoint_meta(config["model"], plant, config)
    k = 101
    with pytest.raises(resume.Interrupted):  # the flag is read once a step (and between fits)
        train(config, seeds, resume.Checkpoints(tmp_path, 0, 0, meta, SignalAfter(N + k), LOG, 4), 1, 2)
    first, second = resume.saved_states(tmp_path)
    assert (first["seeds"], first["step"]) == ([0, 1], N) and second["seeds"] == [2, 3]
    assert k - 5 < second["step"] <= k
    resumed, _ = train(config, seeds, resume.Checkpoints(tmp_path, 0, 0, meta, resume.new_flag(), LOG, 4), 1, 2)
    assert_same_network(ref, resumed)


def test_a_state_file_is_a_checkpoint_evaluate_reads_and_another_runs_state_is_refused(tmp_path):
    config = run_config("ksom")
    meta = pipeline.checkpoint_meta(config["model"], pipeline.make_plant(config["robot"], config["camera"],
                                                                         config["plant"]), config)
    with pytest.raises(resume.Interrupted):
        train(config, [0, 1], resume.Checkpoints(tmp_path, 0, 0, meta, SignalAfter(57), LOG))
    (state,) = resume.saved_states(tmp_path)
    loaded = pipeline.load(state["path"])  # what evaluate does: the network after 57 of N steps
    assert loaded.meta["step"] == 57 and loaded.config["data"]["n_train"] == N and loaded.learner.n_seeds == 2
    other = dict(meta, config={**meta["config"], "model": {**meta["config"]["model"], "sigma": [2.0, 1.0]}})
    with pytest.raises(CheckpointError, match=r"another model.sigma"):
        resume.Checkpoints(tmp_path, 0, 0, other, resume.new_flag(), LOG).load([0, 1], loaded.learner, None)


def test_atomic_writes_leave_the_old_file_or_the_new_one(tmp_path):
    path = tmp_path / "results.json"
    checkpoint.write_atomic(path, '{"a": 1}')
    with pytest.raises(RuntimeError):
        with checkpoint.atomic_path(path) as tmp:
            tmp.write_text('{"a": 2, "half')
            raise RuntimeError("killed while writing")
    assert json.loads(path.read_text()) == {"a": 1} and [p.name for p in tmp_path.iterdir()] == ["results.json"]
    checkpoint.write_atomic(path, '{"a": 3}')
    assert json.loads(path.read_text()) == {"a": 3}
    (tmp_path / f".x.json{checkpoint.TEMP_MARK}123").write_text("{")  # a killed writer's
    checkpoint.remove_stale_temps(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


# ------------------------------------------------------------------------------ the command line
CLI = ["model=ksom", "model.lattice=[3,3,3]", "n_seeds=2", "data.n_train=3000", "eval.n_test=200",
       "eval.fine_steps=1", "compile=false", "log.every=100", "log.figures=false", "log.progress=false"]


def start(args, run_dir: Path, module: str = "vmc_torch.train"):
    return subprocess.Popen([sys.executable, "-m", module, *args, f"hydra.run.dir={run_dir}"], cwd=run_dir.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def wait_for(path_glob, run_dir: Path, proc, timeout=240):
    t0 = time.monotonic()
    while not list(run_dir.glob(path_glob)):
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def load_tensors(path):
    from safetensors.torch import load_file

    return load_file(str(path))


def test_sigint_ends_in_one_line_then_evaluate_and_resume(tmp_path):
    """Ctrl-C after the first checkpoint: exit 130, one line naming the step and the state file, no
    traceback; evaluate says the network is partly trained; resume= ends with the uninterrupted
    run's checkpoint, bit for bit."""
    cut, whole = tmp_path / "cut", tmp_path / "whole"
    proc = start(CLI + ["checkpoint.every_steps=100"], cut)
    wait_for("train_state/seeds_*.safetensors", cut, proc)
    time.sleep(random.Random(0).uniform(0.0, 0.5))
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and err.strip().splitlines()[-1].startswith("interrupted (SIGINT) at step "), err
    (state,) = resume.saved_states(cut / resume.STATE_DIR)
    assert str(state["path"]) in err and f"at step {state['step']} of 3000" in err and f"resume={cut}" in err
    assert not (cut / "checkpoint.safetensors").exists() and not (cut / "results.json").exists()

    ev = subprocess.run([sys.executable, "-m", "vmc_torch.evaluate", f"checkpoint={state['path']}", "n_test=100",
                         "fine_steps=1", f"hydra.run.dir={tmp_path / 'ev'}"], capture_output=True, text=True,
                        timeout=300)
    assert ev.returncode == 0, ev.stderr[-2000:]
    assert f"partly trained: step {state['step']} of 3000" in ev.stderr
    r = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert r["trained_steps"] == state["step"] and r["partly_trained"] is True

    again = subprocess.run([sys.executable, "-m", "vmc_torch.train", *CLI, f"resume={cut}"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr[-2000:]
    ref = start(CLI, whole)
    assert ref.wait(timeout=300) == 0
    a, b = load_tensors(cut / "checkpoint.safetensors"), load_tensors(whole / "checkpoint.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ra, rb = (json.loads((d / "results.json").read_text()) for d in (cut, whole))
    timing = {"train_seconds", "data_seconds", "eval_seconds", "compile_seconds"}
    assert {k: v for k, v in ra.items() if k not in timing} == {k: v for k, v in rb.items() if k not in timing}
    assert not (cut / resume.STATE_DIR).exists()  # the finished checkpoint holds the network


def files_complete(run_dir: Path):
    """Every file a reader opens is complete: JSON parses, safetensors loads (temporary names skipped)."""
    for p in run_dir.rglob("*"):
        if not p.is_file() or checkpoint.TEMP_MARK in p.name:
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".safetensors":
            checkpoint.load(p)


def test_kill_9_leaves_every_file_absent_or_complete_and_the_run_resumes(tmp_path):
    """kill -9 of the run's processes (a 4-seed run: 2 batches in two worker processes) at a random moment
    after the first checkpoint, twice, then a run in the same directory finishes it."""
    run_dir = tmp_path / "run"
    args = CLI + ["n_seeds=4", "seeds_per_batch=2", "workers=2", "checkpoint.every_steps=100"]
    rng = random.Random(9)
    for _ in range(2):
        proc = start(args, run_dir)
        wait_for("train_state/seeds_*.safetensors", run_dir, proc)
        time.sleep(rng.uniform(0.0, 2.0))
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        files_complete(run_dir)
    proc = start(args, run_dir)  # no resume=: the directory's own state (what a requeued job does)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-2000:]
    files_complete(run_dir)
    assert (run_dir / "results.json").is_file()


def test_checkpoint_options_are_checked_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "vmc_torch.train", *CLI, "checkpoint.every_steps=150",
                           f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == ("error: checkpoint.every_steps must be a multiple of "
                                                    "log.every (100), got 150")
    proc = subprocess.run([sys.executable, "-m", "vmc_torch.train", *CLI, f"resume={tmp_path / 'none'}",
                           f"hydra.run.dir={tmp_path}"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "holds no checkpoint of a training run" in proc.stderr.strip().splitlines()[-1]


def test_sigterm_to_the_main_process_stops_every_worker_batch(tmp_path):
    """SIGTERM to the main process only (as `kill PID` or a scheduler sends it) of a run in 2
    worker processes: each batch saves its state (the flag is shared), exit 143, one line naming
    both batches' steps; no process is left; the directory's own state then finishes the run."""
    run_dir = tmp_path / "run"
    args = CLI + ["n_seeds=4", "seeds_per_batch=2", "workers=2", "checkpoint.every_steps=100"]
    proc = start(args, run_dir)
    wait_for("train_state/seeds_*.safetensors", run_dir, proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err[-2000:]
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err and last.startswith("interrupted (SIGTERM) at steps "), err[-2000:]
    states = resume.saved_states(run_dir / resume.STATE_DIR)
    assert [s["seeds"] for s in states] == [[0, 1], [2, 3]]
    assert all(f"{s['step']} (seeds {s['seeds'][0]}-{s['seeds'][-1]})" in last for s in states)
    with pytest.raises(ProcessLookupError):  # the session's processes (the workers) are gone
        os.killpg(proc.pid, 0)
    again = start(args, run_dir)
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err[-2000:]
    assert "continuing from step" in err and (run_dir / "results.json").is_file()
