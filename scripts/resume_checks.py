"""The checks of results/resume.md: runs interrupted and resumed through the command line.

  python scripts/resume_checks.py sigint  --model sc --n-train 50000 --out DIR   # (1) SIGINT, resume, compare
  python scripts/resume_checks.py kill9   --kills 20 --n-train 4000 --out DIR    # (2) kill -9 at random moments
  python scripts/resume_checks.py preempt --n-train 20000 --out DIR              # (3) submitit_local requeue
  python scripts/resume_checks.py cost    --n-seeds 4 --n-train 50000 --out DIR  # (4) checkpointing's cost
  python scripts/resume_checks.py compiled --model ksom --n-train 2000 --out DIR  # compile=true, in process
  python scripts/resume_checks.py write --n-seeds 20 --capacity 72 --out DIR      # one checkpoint's seconds

Each prints a Markdown block (command, numbers, load) for the results page; every run is
`python -m vmc_torch.train` as a user types it (compile=false, log.figures=false).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from vmc_torch import checkpoint

TIMING = {"train_seconds", "data_seconds", "eval_seconds", "compile_seconds"}


def base_args(a) -> list:
    return [f"model={a.model}", f"n_seeds={a.n_seeds}", f"data.n_train={a.n_train}", f"eval.n_test={a.n_test}",
            "compile=false", "log.figures=false", "log.progress=false", f"seed={a.seed}", *a.extra]


def start(args, run_dir, **kw):
    """The train command (run_dir None: Hydra's own, e.g. resume= gives it)."""
    where = [f"hydra.run.dir={run_dir}"] if run_dir is not None else []
    return subprocess.Popen([sys.executable, "-m", "vmc_torch.train", *args, *where],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True, **kw)


def finish(proc, what: str) -> str:
    out, err = proc.communicate()
    if proc.returncode != 0:
        sys.exit(f"{what} failed ({proc.returncode}): {err[-3000:]}")
    return err


def load_tensors(path: Path):
    from safetensors.torch import load_file

    return load_file(str(path))


def same_tensors(a: Path, b: Path) -> bool:
    x, y = load_tensors(a), load_tensors(b)
    return x.keys() == y.keys() and all(x[k].dtype == y[k].dtype and x[k].equal(y[k]) for k in x)


def results_without_timing(run_dir: Path) -> dict:
    r = json.loads((run_dir / "results.json").read_text())
    return {k: v for k, v in r.items() if k not in TIMING}


def load_line() -> str:
    return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())


def commit() -> str:
    return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()


def wait_for_state(run_dir: Path, proc, timeout=3600):
    t0 = time.monotonic()
    while not list((run_dir / "train_state").glob("seeds_*.safetensors")):
        if proc.poll() is not None:
            sys.exit(f"the run ended before its first checkpoint: {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > timeout:
            sys.exit("no checkpoint appeared")
        time.sleep(0.1)


# ------------------------------------------------------------------------------------------ (1)
def cmd_sigint(a) -> None:
    """SIGINT at a random moment of training (after a random delay past start-up), resume=, then
    the same command uninterrupted: the checkpoints' tensors compared bit for bit."""
    out = Path(a.out)
    cut, whole = out / f"{a.model}_cut", out / f"{a.model}_whole"
    args = base_args(a)
    t0 = time.monotonic()
    ref = start(args, whole)
    finish(ref, "uninterrupted run")
    seconds = time.monotonic() - t0
    rng = random.Random(a.seed_delay)
    proc = start(args, cut)
    # training starts after ~start-up; the delay falls in the middle 80 % of the reference's run
    delay = rng.uniform(0.1, 0.7) * seconds
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate()
    line = err.strip().splitlines()[-1] if err.strip() else ""
    again = start(args + [f"resume={cut}"], None)  # continues in cut
    finish(again, "resumed run")
    same = same_tensors(cut / "checkpoint.safetensors", whole / "checkpoint.safetensors")
    same_results = results_without_timing(cut) == results_without_timing(whole)
    print(f"| {a.model} | {a.n_seeds} | {a.n_train} | {delay:.1f} s: `{line[:160]}` | exit {proc.returncode} | "
          f"{'identical' if same else 'DIFFERENT'} | {'identical' if same_results else 'DIFFERENT'} | "
          f"{load_line()} |")


# ------------------------------------------------------------------------------------------ (2)
def check_files(run_dir: Path) -> tuple:
    """-> (files checked, temporary files seen, broken files): JSON parses, safetensors loads, PNG ends."""
    checked, temps, broken = 0, 0, []
    for p in run_dir.rglob("*"):
        if not p.is_file():
            continue
        if checkpoint.TEMP_MARK in p.name:
            temps += 1
            continue
        try:
            if p.suffix == ".json":
                json.loads(p.read_text())
            elif p.suffix == ".safetensors":
                checkpoint.load(p)
            elif p.suffix == ".csv":
                text = p.read_text()
                assert text.endswith("\n")
            elif p.suffix == ".yaml":
                import yaml

                yaml.safe_load(p.read_text())
            elif p.suffix == ".png":
                assert p.read_bytes().endswith(b"IEND\xaeB`\x82")
            else:
                continue
            checked += 1
        except Exception as err:  # a half-written file
            broken.append(f"{p.relative_to(run_dir)} ({type(err).__name__})")
    return checked, temps, broken


def cmd_kill9(a) -> None:
    """kill -9 of the run's process group at `kills` random moments over what an undisturbed run
    takes (training, saving, evaluating, writing), each time starting again in the same directory;
    after each kill every file is checked; then the run is finished and compared with an
    undisturbed one."""
    out = Path(a.out)
    run_dir, whole = out / "killed", out / "whole"
    args = base_args(a) + ["eval.fine_steps=2", f"checkpoint.every_steps={a.every_steps}", "log.every=100"]
    t0 = time.monotonic()
    finish(start(args, whole), "undisturbed run")
    seconds = time.monotonic() - t0
    rng = random.Random(a.seed_delay)
    rows, all_broken, i = [], [], 0
    while i < a.kills:
        proc = start(args, run_dir)  # the directory's own state: continued (as a requeued job would)
        delay = rng.uniform(0.0, seconds)
        try:
            proc.wait(timeout=delay)
            if proc.returncode != 0:
                sys.exit(f"a run failed ({proc.returncode}): {proc.communicate()[1][-3000:]}")
            rows.append(f"-: the run finished before the kill at {delay:.1f} s; "
                        f"{'ok' if same_tensors(run_dir / 'checkpoint.safetensors', whole / 'checkpoint.safetensors') else 'DIFFERENT'}"
                        f" checkpoint; a fresh directory")
            import shutil

            shutil.rmtree(run_dir)
            continue
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        i += 1
        checked, temps, broken = check_files(run_dir)
        all_broken += broken
        states = sorted(p.name for p in (run_dir / "train_state").glob("seeds_*")) if (run_dir / "train_state").exists() else []
        steps = []
        for p in states:
            steps.append(str(checkpoint.load(run_dir / "train_state" / p)[1]["step"]))
        phase = ("after training (evaluating, writing)" if (run_dir / "checkpoint.safetensors").exists() and not states
                 else f"training (saved steps {', '.join(steps)})" if steps else "start-up (nothing saved yet)")
        rows.append(f"{i}: kill -9 at {delay:.1f} s, {phase}: {checked} files complete, {temps} temporary, "
                    f"{len(broken)} broken {broken if broken else ''}")
    finish(start(args, run_dir), "final run")
    checked, temps, broken = check_files(run_dir)
    same = same_tensors(run_dir / "checkpoint.safetensors", whole / "checkpoint.safetensors")
    same_results = results_without_timing(run_dir) == results_without_timing(whole)
    print(f"undisturbed run {seconds:.0f} s; kills at uniform random moments in [0, {seconds:.0f}] s")
    print("\n".join(rows))
    print(f"after the final run: {checked} files complete, {temps} temporary, {len(broken)} broken; "
          f"checkpoint vs undisturbed: {'identical' if same else 'DIFFERENT'}; results.json (timing aside): "
          f"{'identical' if same_results else 'DIFFERENT'}; broken after any kill: {len(all_broken)}; {load_line()}")


# ------------------------------------------------------------------------------------------ (3)
def cmd_preempt(a) -> None:
    """A one-job submitit_local sweep whose job gets submitit's preemption signal (USR2) mid-training:
    it saves its state, submitit requeues it, the requeued job continues; its results.json is
    compared (timing aside) with an undisturbed job's."""
    out = Path(a.out)
    args = base_args(a) + ["checkpoint.every_steps=1000", "log.every=500"]

    def sweep(name):
        return subprocess.Popen([sys.executable, "-m", "vmc_torch.train", "-m", "hydra/launcher=submitit_local",
                                 "hydra.launcher.timeout_min=60", *args, f"hydra.sweep.dir={out / name}"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)

    finish(sweep("undisturbed"), "undisturbed sweep")
    proc = sweep("preempted")
    t0 = time.monotonic()
    while not list((out / "preempted").glob("*/train_state/seeds_*.safetensors")):
        if proc.poll() is not None or time.monotonic() - t0 > 3600:
            sys.exit(f"the job ended before its first checkpoint: {proc.communicate()[1][-2000:]}")
        time.sleep(0.1)
    job_dir = next((out / "preempted").glob("*/train_state")).parent
    time.sleep(random.Random(a.seed_delay).uniform(0.0, 5.0))
    # the job's task process: the one whose command line runs submitit's job pickle
    task = None
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(b"submitit.core._submit" in c for c in cmd) and str(out / "preempted").encode() in b" ".join(cmd):
                task = int(pid)
    if task is None:
        sys.exit("no submitit task process found")
    step_before = checkpoint.load(next((job_dir / "train_state").glob("seeds_*.safetensors")))[1]["step"]
    os.kill(task, signal.SIGUSR2)
    finish(proc, "preempted sweep")
    logs = sorted((out / "preempted" / ".submitit").rglob("*_log.*"))
    log = "\n".join(p.read_text() for p in logs)
    line = next((ln for ln in log.splitlines() if ln.startswith("interrupted (SIGUSR2)")), "(no line)")
    requeued = "Requeued job" in log
    again = next((ln for ln in log.splitlines() if ln.startswith("continuing from step")), "(no line)")
    same = results_without_timing(job_dir) == results_without_timing(out / "undisturbed" / job_dir.name)
    print(f"preemption signal to pid {task} after the state of step {step_before}; job's line: `{line[:200]}`; "
          f"requeued: {requeued}; the requeued job: `{again[:120]}`; results.json (timing aside) vs undisturbed job: {'identical' if same else 'DIFFERENT'}; "
          f"{load_line()}")


# ------------------------------------------------------------------------------------------ (4)
def cmd_cost(a) -> None:
    """The same run with checkpointing off (every_minutes=0), at the default interval, and every
    `--every-steps` steps, alternated `--repeats` times: train_seconds of each."""
    out = Path(a.out)
    settings = {"off": ["checkpoint.every_minutes=0"], "default": [],
                f"every {a.every_steps} steps": [f"checkpoint.every_steps={a.every_steps}", "checkpoint.every_minutes=0"]}
    times = {k: [] for k in settings}
    loads = []
    for r in range(a.repeats):
        for name, extra in settings.items():
            run_dir = out / f"{name.replace(' ', '_')}_{r}"
            finish(start(base_args(a) + ["log.tensorboard=false"] + extra, run_dir), name)
            times[name].append(json.loads((run_dir / "results.json").read_text())["train_seconds"])
            loads.append(load_line())
    off = min(times["off"])
    for name, ts in times.items():
        print(f"| {name} | {' / '.join(f'{t:.1f}' for t in ts)} | {100 * (min(ts) / off - 1):+.1f} % |")
    print("loads after each run: " + "; ".join(loads))


# ------------------------------------------------------------------------------------ compiled
class StopAfter:
    """A stop flag that reads 0 for k - 1 reads, then SIGINT (the stop callback reads it once a step)."""

    def __init__(self, k: int):
        self.k, self.reads = k, 0

    @property
    def value(self):
        self.reads += 1
        return int(signal.SIGINT) if self.reads >= self.k else 0


def cmd_compiled(a) -> None:
    """The library with compile=true: a stop at a random step and the resume, vs one compiled fit."""
    import torch
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from vmc_torch import config as _  # noqa: F401  (registers the schemas)
    from vmc_torch import pipeline, resume
    from vmc_torch.paths import conf_dir

    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"model={a.model}", f"data.n_train={a.n_train}"])
    config = OmegaConf.to_container(cfg, resolve=True)
    plant = pipeline.make_plant(config["robot"], config["camera"], config["plant"])
    seeds = list(range(a.n_seeds))

    def train(ck=None):
        return pipeline.train(plant, config["model"], seeds, a.n_train, log_every=100, compile="true",
                              checkpoints=ck)

    ref = train()
    k = random.Random(a.seed_delay).randrange(1, a.n_train)
    meta = pipeline.checkpoint_meta(config["model"], plant, config)
    out = Path(a.out) / f"compiled_{a.model}"
    try:
        train(resume.Checkpoints(out, 0, 0, meta, StopAfter(k), 100))
    except resume.Interrupted:
        pass
    got = train(resume.Checkpoints(out, 0, 0, meta, resume.new_flag(), 100))
    diffs = {key: float((ref.learner.state[key].double() - got.learner.state[key].double()).abs().max())
             for key in ref.learner.state if not torch.equal(ref.learner.state[key], got.learner.state[key])}
    print(f"| {a.model} | {a.n_seeds} | {a.n_train} | {k} | compiled {ref.compiled}/{got.compiled} | "
          f"{'identical' if not diffs else 'max |diff| ' + str(diffs)} | {load_line()} |")


def cmd_write(a) -> None:
    """What one checkpoint costs a run of n_seeds sc networks: the seconds to save (and load) a
    batch's state whose banks hold `--capacity` slots (a 50,000-sample sc run ends near 48-72)."""
    import shutil

    import torch

    from vmc_torch import pipeline, resume
    from vmc_torch.learners import build_learner

    torch.set_num_threads(1)
    plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"}, _camera(), {})
    lr = build_learner(a.model, a.n_seeds, a.n_train, plant.n_joints, "cpu", torch.float32)
    lr.init_state(pipeline.seed_generators(range(a.n_seeds), "cpu", 0))
    if hasattr(lr, "grow"):
        lr.grow(a.capacity)
    out = Path(a.out) / "write"
    ck = resume.Checkpoints(out, 0, 0, {"config": {}, "plant": "x"}, resume.new_flag(), 500, a.n_seeds)
    seeds = list(range(a.n_seeds))
    moves = torch.zeros(a.n_seeds)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        path = ck.save(seeds, lr, 1, moves, torch.Generator().manual_seed(0), 0.0)
        times.append(time.perf_counter() - t0)
    size = path.stat().st_size
    t0 = time.perf_counter()
    ck.load(seeds, lr, None)
    load_s = time.perf_counter() - t0
    shutil.rmtree(out)
    print(f"| {a.model} | {a.n_seeds} | {a.capacity} | {size / 2**20:.0f} MiB | save {min(times):.2f} s "
          f"(of {', '.join(f'{t:.2f}' for t in times)}) | load {load_s:.2f} s | "
          f"{100 * min(times) / 300:.2f} % of a 5-minute interval | {load_line()} |")


def _camera():
    import yaml

    from vmc_torch.paths import conf_dir

    return yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("check", choices=["sigint", "kill9", "preempt", "cost", "compiled", "write"])
    p.add_argument("--capacity", type=int, default=72)
    p.add_argument("--model", default="sc")
    p.add_argument("--n-seeds", type=int, default=1)
    p.add_argument("--n-train", type=int, default=50_000)
    p.add_argument("--n-test", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seed-delay", type=int, default=0, help="seed of the random moments")
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--every-steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--out", required=True)
    p.add_argument("extra", nargs="*", help="more overrides for every run (e.g. seeds_per_batch=2 workers=2)")
    a = p.parse_args()
    Path(a.out).mkdir(parents=True, exist_ok=True)
    print(f"<!-- {' '.join(sys.argv)} | commit {commit()} | {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} -->")
    {"sigint": cmd_sigint, "kill9": cmd_kill9, "preempt": cmd_preempt, "cost": cmd_cost,
     "compiled": cmd_compiled, "write": cmd_write}[a.check](a)


if __name__ == "__main__":
    main()
