"""The library's pipeline: build a plant and a learner from plain values, train S networks (in
batches of seeds, `seed_batches`; on a CPU `workers` processes run batches at once), save and
load checkpoints, evaluate on isolated targets and track paths.  The entry points (train, evaluate, calibrate) are thin Hydra
shells over these functions; scripts and tests call them directly.

Random streams: seed s draws its initial conditions from generator 4 s, its training data from
4 s + 1, its learner's own streams (exploration) from 4 s + 2; sensor noise is one stream for the
batch, 4 seed_0 + 3.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import platform
import signal
import sys
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence

import torch

from . import checkpoint
from .errors import CheckpointError, ConfigError
from .learners import LEARNERS, Learner, UnitPlant, build_learner, get_learner
from .learners.compiled import (AUTO_MIN_STEPS, CompileLedger, compile_in_process, compile_setting, compile_support,
                                 resolve_compile)
from .metrics import TARGET_DIM, criterion_report
from .plant import Plant
from .tasks import isolated_targets, run_isolated


def make_plant(robot: Mapping, camera: Mapping, plant: Mapping, device="cpu", dtype=torch.float32) -> Plant:
    """The plant of a run: robot {urdf, end_link, learned_joints?}, camera {cameras: [...]},
    plant {box_lo?, box_hi?, noise_px?, round_px?, led_offset?} (plain mappings).  led_offset (m,
    end link frame): the end point is an LED there (a copy of the URDF with a link `led`,
    vmc_torch.render.led_robot): the analytic twin of the rendered plant."""
    if plant.get("led_offset") is not None:
        from .render import led_robot

        robot = led_robot(robot, plant["led_offset"])
    return Plant.from_config(robot, camera, plant, device=device, dtype=dtype)


def model_options(model: Mapping) -> tuple:
    """A `model` mapping {name, **options} -> (name, options)."""
    options = dict(model)
    name = options.pop("name", None)
    if name is None:
        raise ConfigError(f"model needs a name ({' | '.join(LEARNERS)})")
    return name, options


def seed_generators(seeds: Sequence[int], device, stream: int) -> List[torch.Generator]:
    """One generator per network: stream 0 = initial conditions, 1 = training data, 2 = the
    learner's own random streams (exploration), 3 = sensor noise (one for the batch)."""
    return [torch.Generator(device=device).manual_seed(4 * s + stream) for s in seeds]


def make_training_data(plant: Plant, seeds: Sequence[int], n_train: int):
    """Each seed's own data stream (§4.2 step 2): theta [S, N, 6] rad, x [S, N, 3] m, u [S, N, 4] px."""
    parts = [plant.sample_workspace(n_train, generator=g) for g in seed_generators(seeds, plant.device, 1)]
    return tuple(torch.stack([p[i] for p in parts]) for i in range(3))


def draw_streams(learner: Learner, seeds: Sequence[int], n_train: int) -> Dict[str, torch.Tensor]:
    """The learner's own random streams for n_train steps of each seed ([S, n_train, ...] each),
    from each seed's stream-2 generator (so batched seeds equal separate runs)."""
    per_seed = [learner.draw_streams(n_train, g) for g in seed_generators(seeds, learner.device, 2)]
    return {k: torch.stack([p[k] for p in per_seed]) for k in (per_seed[0] if per_seed else {})}


@dataclass
class Trained:
    """What `train` returns: the learner (seed axis = the seeds in order), the plant it was
    trained on, and the seconds spent making data, training and compiling the training step
    (compile=True; apart from train_seconds).  Several batches: the whole run, start and join
    included, less the data and compile seconds (the slowest process's where they ran at once)."""

    learner: Learner
    plant: Plant
    data_seconds: float
    train_seconds: float
    compile_seconds: float = 0.0
    compiled: bool = False  # the training step ran compiled (compile requested and the platform could)
    batches: List[List[int]] = None  # the seeds of each batch trained in one pass (seed_batches)
    workers: int = 1  # processes that ran the batches


def train(plant: Plant, model: Mapping, seeds: Sequence[int], n_train: int, *, noise_seed: Optional[int] = None,
          workers: int = 0, log_dir: Optional[Path] = None, log_every: int = 500, progress: bool = False,
          compile="false", sync_check: bool = False, steps_per_call: int = 0,
          checkpoints=None, seeds_per_batch: int = 0, warm_up: bool = True) -> Trained:
    """Train one network per seed on its own data stream of n_train samples.

    model: {name, **options} (see each learner's Options); noise_seed: the sensor-noise stream's
    seed (default seeds[0]); seeds_per_batch: the seeds trained in one pass (0: SEEDS_PER_BATCH;
    see seed_batches: the partition, and so every network, depends on nothing else); workers:
    processes on a CPU that run batches at once (0 = auto: one per core, at most one per batch;
    no effect on any number); log_dir: TensorBoard events into log_dir/tb/seed_<k> (None: none);
    compile: true | false | auto (or a bool): the training step compiled by torch.compile
    (vmc_torch.learners.compiled; auto: where inductor's cache holds this job's graphs, or the run
    is long enough to repay compiling them, see resolve_compile; falls back to the eager
    step, with a one-line message, where the platform has no compiler); steps_per_call: compiled
    steps per call of one graph (Learner.fit; 0: the default, learners.compiled.STEPS_PER_CALL);
    sync_check: on CUDA every training step runs under torch.cuda.set_sync_debug_mode("error").
    warm_up: compile=auto on a cold cache (training eagerly) with a core to spare: a detached
    background process compiles the job, so that the next run finds it cached (_warm_up_in_background).
    checkpoints: a vmc_torch.resume.Checkpoints: each batch of seeds continues from its saved state,
    saves it as that says and at an interrupt (then raises resume.Interrupted); None: neither."""
    seeds = list(seeds)
    noise_seed = seeds[0] if noise_seed is None else noise_seed
    name, _ = model_options(model)
    # a model-based learner trains nothing: one batch
    batches = [seeds] if get_learner(name).model_based else seed_batches(seeds, seeds_per_batch, plant.device)
    n_workers = batch_workers(workers, len(batches), plant.device)
    ledger = CompileLedger.default()
    keys = {len(b): compile_key(model, plant, len(b), n_train, steps_per_call) for b in batches}
    warm = all(ledger.holds(k) for k in keys.values())
    setting, compile = compile_setting(compile), resolve_compile(compile, plant.device, n_train, warm=warm)
    _FORKED.update(plant=plant, model=dict(model), n_train=n_train, noise_seed=noise_seed, log_dir=log_dir,
                   log_every=log_every, compile=compile, steps_per_call=steps_per_call, checkpoints=checkpoints,
                   sync_check=sync_check, ledger=ledger, keys=keys)
    release = None  # the warm-up's start signal: closed when this run's training ends
    try:
        if (setting == "auto" and not compile and not warm and warm_up and n_train >= AUTO_MIN_STEPS
                and plant.device.type == "cpu" and (os.cpu_count() or 1) > n_workers
                and compile_support(plant.device) is None):
            pid, release = _warm_up_in_background(batches)
            print(f"compile=auto: inductor's cache does not hold this job's graphs, so it trains eagerly; "
                  f"once training ends a background process (pid {pid}) compiles them for the next run",
                  file=sys.stderr)
        if len(batches) == 1:
            with batch_threads(plant.device):
                out = _run_batch(batches[0], progress)
            out.batches, out.workers = batches, 1
            return out
        t0 = time.perf_counter()
        if n_workers == 1:  # one after the other, in this process
            with batch_threads(plant.device):
                parts = [_as_part(_run_batch(b, progress and i == 0)) for i, b in enumerate(batches)]
            data_seconds, compile_seconds = sum(p[2] for p in parts), sum(p[3] for p in parts)
        else:  # fork: the workers share the plant as it is (nothing is re-imported or pickled)
            parts = map_forked(_train_shard, [(b, progress and i == 0) for i, b in enumerate(batches)], n_workers)
            data_seconds, compile_seconds = max(p[2] for p in parts), max(p[3] for p in parts)
    finally:
        _FORKED.clear()
        if release is not None:
            os.close(release)
    learner = join_seeds(plant, model, n_train, batches, [p[0] for p in parts])
    learner.compact()
    learner.robot_moves_per_sample = torch.cat([p[1] for p in parts]).to(plant.device)
    return Trained(learner, plant, data_seconds, time.perf_counter() - t0 - data_seconds - compile_seconds,
                   compile_seconds, all(p[4] for p in parts), batches, n_workers)


SEEDS_PER_BATCH = 10  # seeds trained in one pass where seeds_per_batch is not given


def seed_batches(seeds: Sequence[int], seeds_per_batch: int = 0, device="cpu") -> List[List[int]]:
    """The seeds trained (and evaluated) in one pass each: consecutive runs of seeds_per_batch
    seeds (0: SEEDS_PER_BATCH), the last one shorter; on a GPU all in one.  Nothing else (not the
    cores, not `workers`) changes it, so neither changes a network."""
    seeds = list(seeds)
    if seeds_per_batch < 0:
        raise ConfigError(f"seeds_per_batch must be >= 1 (0: the default, {SEEDS_PER_BATCH}), got {seeds_per_batch}")
    size = len(seeds) if torch.device(device).type != "cpu" else (seeds_per_batch or SEEDS_PER_BATCH)
    return [seeds[i:i + size] for i in range(0, len(seeds), max(size, 1))] or [[]]


def batch_workers(workers: int, n_batches: int, device) -> int:
    """Processes that run the batches at once: `workers` (0 = auto: one per core), at most one per
    batch; one on a GPU."""
    if torch.device(device).type != "cpu":
        return 1
    return max(1, min(workers or os.cpu_count() or 1, n_batches))


@contextlib.contextmanager
def batch_threads(device):
    """What every batch runs under, in this process or a worker, so that where it runs changes no
    number: on a CPU one torch thread (the step's tensors are small) and denormals flushed."""
    if torch.device(device).type != "cpu":
        yield
        return
    threads = torch.get_num_threads()
    _batch_settings()
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _batch_settings() -> None:
    """What batch_threads sets, for a worker process that runs batches only: one torch thread,
    denormals flushed (as the entry points set it for the whole process)."""
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)


def compile_key(model: Mapping, plant: Plant, n_seeds: int, n_train: int, steps_per_call: int = 0) -> str:
    """What a batch's compiled graphs depend on: the learner and its options, the batch size, the
    run's length (its schedules), the plant (its fingerprint), device and dtype; the torch and
    package sources are the ledger's (CompileLedger)."""
    return repr(sorted(dict(model).items())) + repr((n_seeds, n_train, steps_per_call, str(plant.device),
                                                     str(plant.dtype), checkpoint.plant_fingerprint(plant)))


def provenance(run: "Trained", compile_requested) -> Dict:
    """results.json's `provenance`: how the networks were made (torch, compiled or eager, the
    batches of seeds, the workers, the CPU and its vector ISA)."""
    return {"torch": torch.__version__, "compile": str(compile_requested), "compiled": bool(run.compiled),
            "batches": [[b[0], b[-1]] for b in (run.batches or []) if b],
            "seeds_per_batch": max((len(b) for b in run.batches or [[]]), default=0),
            "workers": run.workers, "threads_per_batch": 1 if run.plant.device.type == "cpu" else None,
            "cpu": cpu_model(), "isa": torch.backends.cpu.get_cpu_capability(), "python": platform.python_version()}


def cpu_model() -> str:
    """The CPU's model name (Linux: /proc/cpuinfo), else what platform says."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def join_seeds(plant: Plant, model: Mapping, n_train: int, shards: Sequence[Sequence[int]],
               states: Sequence[Dict[str, torch.Tensor]]) -> Learner:
    """One learner from the states of shards of seeds, joined along the seed axis (padded banks
    grown to the largest capacity first)."""
    name, options = model_options(model)
    parts = []
    # not copied (1.4 s of a 20-seed sc run: 1.1 GB): nothing here writes to the shards' tensors
    # (grow pads into new ones) and torch.cat gives the joined learner its own
    for sh, state in zip(shards, states):
        lr = build_learner(name, len(sh), n_train, plant.n_joints, plant.device, plant.dtype, **options)
        lr.load_state_dict(state, copy=False)
        parts.append(lr)
    if hasattr(parts[0], "grow"):
        capacity = max(lr.capacity for lr in parts)
        for lr in parts:
            lr.grow(capacity)
    joined = build_learner(name, sum(len(sh) for sh in shards), n_train, plant.n_joints, plant.device, plant.dtype,
                           **options)
    joined.load_state_dict({k: torch.cat([lr.state[k] for lr in parts]) for k in parts[0].state}, copy=False)
    return joined


_FORKED: Dict = {}  # what the forked shard workers read (set just before the pool starts)


def map_forked(fn: Callable, args: Sequence[tuple], workers: int) -> list:
    """[fn(*a) for a in args] in `workers` forked processes (they share this one's objects as they
    are).  Done, the pool is closed and joined (its workers end on their own); on an error it is
    terminated.  A worker ends on SIGTERM outside a batch whatever thread the signal lands on: a
    Python-level handler inherited from the main process runs only in a worker's main thread,
    which may sit blocked on the pool's queue, and terminate() then waited on it for ever."""
    pool = multiprocessing.get_context("fork").Pool(workers, initializer=_default_sigterm)
    try:
        out = pool.starmap(fn, args)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
    return out


def _default_sigterm() -> None:
    """A pool worker's SIGTERM: the default action (a batch sets its own while it trains)."""
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _warm_up_in_background(batches: Sequence[Sequence[int]]):
    """Fork a process, detached from this one's session and output, at the lowest priority, that
    waits until this run's training has ended (it competes with no timed step: two compiling and
    training processes on two cores slowed eager training by 20-50 %), then trains the first
    batch of each batch size compiled (the same shapes, so the same graphs), enters each in the
    compile ledger and exits; its results are thrown away.  -> (its pid, the fd to close when
    training has ended: the child starts then, or when this process dies)."""
    start_read, start_write = os.pipe()
    pid = os.fork()
    if pid:
        os.close(start_read)
        return pid, start_write
    try:  # the child: never returns
        os.close(start_write)
        os.setsid()  # a Ctrl-C of the run is not the warm-up's
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        null = os.open(os.devnull, os.O_RDWR)
        for fd in (0, 1, 2):
            os.dup2(null, fd)
        os.nice(19)
        os.read(start_read, 1)  # end of file: the parent closed it (training ended) or died
        _batch_settings()
        compile_in_process()
        _FORKED.update(compile=True, checkpoints=None, log_dir=None)
        for b in {len(b): b for b in reversed(batches)}.values():
            _run_batch(list(b), False)
    finally:
        os._exit(0)


def _run_batch(seeds, progress) -> Trained:
    """One batch of seeds with the run's arguments (_FORKED), in this process; a compiled batch
    is entered in the compile ledger (its graphs are in inductor's cache now)."""
    a = _FORKED
    out = _train_batch(a["plant"], a["model"], seeds, a["n_train"], a["noise_seed"], a["log_dir"], a["log_every"],
                       progress, a["compile"], a["sync_check"], a["steps_per_call"], checkpoints=a["checkpoints"])
    if out.compiled:
        a["ledger"].record(a["keys"][len(seeds)])
    return out


def _train_shard(seeds, progress):
    """A batch in a worker process -> _as_part's tuple."""
    _batch_settings()
    setup = 0.0  # importing inductor's config (~1.8 s): compile time, as StepRunner books it
    if _FORKED["compile"]:
        t0 = time.perf_counter()
        compile_in_process()
        setup = time.perf_counter() - t0
    return _as_part(_run_batch(seeds, progress), setup)


def _as_part(out: Trained, setup: float = 0.0):
    """A trained batch as train() joins it: (state on the CPU, robot moves per sample, data
    seconds, compile seconds, compiled).  The learner's own state, not a snapshot (state_dict
    clones): the learner ends with this call; the set-up is compile time only where the step
    compiled (StepRunner's rule: a fallback books none)."""
    return ({k: v.cpu() for k, v in out.learner.state.items()}, out.learner.robot_moves_per_sample.cpu(),
            out.data_seconds, out.compile_seconds + (setup if out.compiled else 0.0), out.compiled)


def _train_batch(plant, model, seeds, n_train, noise_seed, log_dir, log_every, progress, compile=False,
                 sync_check=False, steps_per_call=0, checkpoints=None) -> Trained:
    """Data, then every seed of `seeds` trained in one pass (per-seed TensorBoard scalars);
    with `checkpoints` (vmc_torch.resume.Checkpoints) from the batch's saved state, in fits that
    end at each checkpoint (Learner.fit's stop), raising resume.Interrupted after the one a
    signal asked for."""
    from .tb import RunLogger

    device = plant.device
    name, options = model_options(model)
    learner = build_learner(name, len(seeds), n_train, plant.n_joints, device, plant.dtype, **options)
    learner.init_state(seed_generators(seeds, device, 0))
    if learner.model_based:  # plans with the model: nothing to learn, no data
        learner.set_model(plant)
        learner.fit()
        return Trained(learner, plant, 0.0, 0.0)
    t0 = time.perf_counter()
    theta, x, u = make_training_data(plant, seeds, n_train)
    data_seconds = time.perf_counter() - t0
    norm = plant.normaliser
    uplant = UnitPlant(plant, limiter=learner.limiter, generator=seed_generators([noise_seed], device, 3)[0])
    logger = RunLogger(log_dir, seeds) if log_dir is not None else None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_train, desc=f"train {name} x{len(seeds)}", unit="step", mininterval=1.0)
    t0 = time.perf_counter()
    streams = draw_streams(learner, seeds, n_train)
    on_log = (lambda t, means: logger.train_scalars(t, means, learner)) if logger is not None else None
    fit = dict(on_log=on_log, log_every=log_every, progress=bar, compile=compile, sync_check=sync_check,
               steps_per_call=steps_per_call)
    if checkpoints is None:
        learner.fit(norm.u_to_unit(u), norm.theta_to_unit(theta), uplant, x_train=x, streams=streams, **fit)
        compile_seconds = learner.compile_seconds
    else:
        from .resume import Interrupted

        step, moves, seconds = checkpoints.load(seeds, learner, uplant.generator)
        if bar is not None:
            bar.update(step)
        u, theta = norm.u_to_unit(u), norm.theta_to_unit(theta)
        compile_seconds, stop = 0.0, checkpoints.stopper()
        with checkpoints.batch_signals():
            while step < n_train:  # one fit per checkpoint interval, each from the step the last ended at
                learner.fit(u[:, step:], theta[:, step:], uplant, x_train=x[:, step:], t_offset=step,
                            streams={k: v[:, step:] for k, v in streams.items()}, stop=stop, **fit)
                step, moves = step + learner.steps_done, moves + learner.robot_moves
                compile_seconds += learner.compile_seconds
                if step < n_train or checkpoints.stopping or checkpoints.keeps_finished(seeds):
                    checkpoints.save(seeds, learner, step, moves, uplant.generator,
                                     seconds + time.perf_counter() - t0 - compile_seconds)
                    stop = checkpoints.stopper()  # the next interval from now
                if checkpoints.stopping:
                    if bar is not None:
                        bar.close()
                    raise Interrupted(checkpoints.flag.value)
        learner.robot_moves_per_sample = moves / max(n_train, 1)  # as one fit: the sum over every step
        t0 -= seconds  # the seconds of the runs this one continues
    if device.type == "cuda":
        torch.cuda.synchronize()
    train_seconds = time.perf_counter() - t0 - compile_seconds
    learner.compact()
    if bar is not None:
        bar.close()
    if logger is not None:
        logger.close()
    return Trained(learner, plant, data_seconds, train_seconds, compile_seconds, getattr(learner, "compiled", False))


# ------------------------------------------------------------------------------------ checkpoints
def checkpoint_meta(model: Mapping, plant: Plant, config: Mapping) -> Dict:
    """What every checkpoint of a run carries (besides seeds and step): learner, lattice, the plant's
    fingerprint and the run's config (plain)."""
    name, options = model_options(model)
    return {"model": name, "lattice": list(options.get("lattice", [])), "plant": checkpoint.plant_fingerprint(plant),
            "config": dict(config)}


def save(path: Path, learner: Learner, plant: Plant, seeds: Sequence[int], config: Mapping,
         extra: Optional[Mapping] = None) -> None:
    """A checkpoint: the learner's tensors, with the run's config (plain), seeds and the plant's
    fingerprint in the metadata (and `extra`, plain values)."""
    meta = {"model": learner.name, "lattice": list(getattr(learner.options, "lattice", [])), "n_seeds": learner.n_seeds,
            "seeds": list(seeds), "step": learner.n_train, "plant": checkpoint.plant_fingerprint(plant),
            "config": dict(config), **(extra or {})}
    checkpoint.save(path, learner.state_dict(), meta)


@dataclass
class Loaded:
    """A checkpoint rebuilt: the learner, the plant it was trained on, the metadata, and the
    training run's config (plain mappings)."""

    learner: Learner
    plant: Plant
    meta: Dict
    config: Dict


def load(path, device="cpu", dtype=torch.float32, reach: Optional[Mapping] = None) -> Loaded:
    """The learner and plant of a checkpoint; `reach` {option: value} changes the learner's
    test-time options (Learner.test_time_options) from what it was trained with."""
    tensors, meta = checkpoint.load(path)
    try:
        config = meta["config"]
        model = dict(config["model"])
        name = model.pop("name")
        cls = get_learner(name)
        known = {f.name for f in fields(cls.Options)}
        for key, kept in cls.REMOVED_OPTIONS.items():
            if key in model and kept is not None and model[key] != kept:
                raise CheckpointError(f"checkpoint {str(path)!r} was trained with model.{key}={model[key]!r}, an option "
                                      f"this version removed (it keeps {key}={kept!r} only)")
        options = {k: v for k, v in model.items() if k in known}  # older checkpoints kept every learner's fields
        for key, value in (reach or {}).items():
            if key not in cls.test_time_options():
                raise ConfigError(f"reach.{key} is not a test-time option of model={name}. "
                                  f"Available: {', '.join(cls.test_time_options()) or 'none'}")
            options[key] = value
        plant = make_plant(config["robot"], config["camera"], config.get("plant", {}), device=device, dtype=dtype)
        learner = build_learner(name, meta["n_seeds"], config["data"]["n_train"], plant.n_joints, device, dtype,
                                **options)
    except (KeyError, TypeError, AttributeError) as err:
        raise CheckpointError(f"checkpoint {str(path)!r} has a config this version cannot read ({err!r})") from None
    checkpoint.check_compatible(meta, fingerprint=checkpoint.plant_fingerprint(plant), path=str(path))
    learner.load_state_dict(tensors)
    learner.compact()
    if learner.model_based:
        learner.set_model(plant)
    return Loaded(learner, plant, meta, config)


# ------------------------------------------------------------------------------------ evaluation
def evaluate_isolated(learner: Learner, plant: Plant, n_test: int, criteria: Sequence, fine_steps: int,
                      seed: int = 12345, chunk: int = 8192, limiter: Optional[bool] = None,
                      noise_seed: Optional[int] = None, normaliser=None,
                      workers: int = 1, compile: bool = False,
                      seeds_per_batch: int = 0) -> Dict[str, Dict[str, torch.Tensor]]:
    """§5.3.1: n_test random reachable targets of `plant` (the same for every seed: `seed`), every
    criterion, coarse + fine_steps fine moves -> {criterion: reach_errors dict of [k+1, S, T]}.
    normaliser: the network's units when `plant` is not the one it was trained on (deployment).
    The networks reach in the batches of `seed_batches` (seeds_per_batch, as training), each
    with chunk // S targets a chunk, one torch thread; workers: CPU processes that run batches at
    once (0 = auto, one per core; no effect on any number); one batch where the plant draws
    sensor noise (one stream for the batch).  compile: each chunk's reach through torch.compile
    (tasks.run_isolated; a graph per criterion and chunk shape, minutes each on a CPU with a cold
    cache: docs/performance.md)."""
    g = torch.Generator(device=plant.device).manual_seed(seed)
    targets = isolated_targets(plant, n_test, g)
    noise = None if noise_seed is None else torch.Generator(device=plant.device).manual_seed(noise_seed)
    uplant = UnitPlant(plant, limiter=learner.limiter if limiter is None else limiter, generator=noise,
                       normaliser=normaliser)
    S = learner.n_seeds
    one = uplant.draws_noise or learner.model_based
    batches = [list(range(S))] if one else seed_batches(range(S), seeds_per_batch, plant.device)
    _FORKED.update(eval=(learner, uplant, targets, list(criteria), fine_steps, max(1, chunk // S), compile))
    try:
        if len(batches) == 1:
            with batch_threads(plant.device):
                return run_isolated(learner, uplant, targets, list(criteria), fine_steps, max(1, chunk // S) * S,
                                    compile=compile)
        n_workers = batch_workers(workers, len(batches), plant.device)
        if n_workers == 1:
            with batch_threads(plant.device):
                parts = [_evaluate_batch(b) for b in batches]
        else:  # fork: the workers share the learner and plant as they are
            parts = map_forked(_evaluate_shard, [(b,) for b in batches], n_workers)
    finally:
        _FORKED.clear()
    return {c: {k: torch.cat([p[c][k] for p in parts], dim=TARGET_DIM[k] - 1) for k in parts[0][c]} for c in parts[0]}


def _evaluate_batch(index):
    """run_isolated for the seeds `index` (positions), with the run's targets a chunk."""
    learner, uplant, targets, criteria, fine_steps, per_chunk, compile = _FORKED["eval"]
    errors = run_isolated(learner.select_seeds(index), uplant, targets, criteria, fine_steps,
                          per_chunk * len(index), compile=compile)
    return {c: {k: v.cpu() for k, v in e.items()} for c, e in errors.items()}


def _evaluate_shard(index):
    """_evaluate_batch in a worker process, under batch_threads' settings."""
    _batch_settings()
    if _FORKED["eval"][-1]:
        compile_in_process()
    return _evaluate_batch(index)


def reports(errors: Mapping[str, Mapping[str, torch.Tensor]], report_step: int) -> Dict[str, Dict]:
    """{criterion: results.json block} (DESIGN.md schema)."""
    return {c: criterion_report(e, report_step) for c, e in errors.items()}


def track(learner: Learner, uplant: UnitPlant, points: torch.Tensor, criterion, fine_steps: int, online: bool,
          neighbourhood: bool, sigma: float = 1.0):
    """The paper's protocol (§5.3.2-5.3.3) for one criterion: a reach per point [P, 3] m in order,
    each from where the arm was left (the first from the zero configuration), with optional online
    learning on a copy of the learner (vmc_torch.tracking.track_path, mode=reach).
    -> (reach_errors dict of [k+1, S, P], final theta [S, P, 6] rad)."""
    from .tracking import TrackOptions, track_path

    plant = uplant.plant
    x = points.to(device=plant.device, dtype=plant.dtype)
    opts = TrackOptions(mode="reach", neighbourhood=neighbourhood, sigma=sigma)
    errors, theta, _ = next(iter(track_path(learner, uplant, plant.project(x), x, [criterion], fine_steps, online,
                                            opts).values()))
    return errors, theta


__all__ = ["make_plant", "model_options", "seed_generators", "make_training_data", "Trained", "train",
           "seed_batches", "batch_workers", "batch_threads", "compile_key", "provenance", "join_seeds",
           "checkpoint_meta", "save", "Loaded", "load", "evaluate_isolated", "reports", "track"]
