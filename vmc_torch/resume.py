"""Training that survives an interruption: checkpoints of a batch's training state (every N steps,
every M minutes, at an interrupt), the interrupt itself (SIGINT, SIGTERM, a cluster's preemption
signal) and the resume to the network an uninterrupted run gives.

A batch of seeds' training state at step t (one safetensors file, `Checkpoints.path`): the
learner's state as it is (bank headroom included), the robot moves so far [S] and the sensor-noise
generator's state, with the step, the seeds and the run's config in its metadata; the file is also
a checkpoint `evaluate` loads (a network trained for t of n_train steps).  Not saved, re-derived
the same: the data and the learner's own random streams (pipeline draws them up front from each
seed's generators), the schedules (a function of t) and the initial conditions (overwritten).
A fit from step t on the saved state takes the steps an unbroken fit takes: its chunk checks and
look-ahead windows change no number (tests/test_resume.py checks the tensors bit for bit).

The stop flag is one byte of shared memory, made before the seeds' worker processes fork: any
process that gets a signal sets it, every batch stops after its current step and saves its state.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence

import torch

from . import checkpoint
from .errors import CheckpointError

STATE_DIR = "train_state"  # in the run directory: one file per batch of seeds
PREFIX = "resume."  # tensors of a state file that are not the learner's


class Interrupted(Exception):
    """Training (or what followed it) stopped by a signal; `signum` the signal's number."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        try:
            return signal.Signals(self.signum).name
        except ValueError:
            return str(self.signum)


def new_flag():
    """A stop flag shared with processes forked later: the number of the signal that asked (0: none)."""
    return multiprocessing.get_context("fork").RawValue("i", 0)


@dataclass
class Checkpoints:
    """Where and when a run's batches save their training state.

    directory: <run dir>/train_state; every_steps: a checkpoint at every multiple of this step (0:
    none); every_minutes: one at the first log point this long after the last (0: none); meta: the
    run's metadata (pipeline.checkpoint_meta without the step); flag: new_flag(), set by a signal."""

    directory: Path
    every_steps: int = 0
    every_minutes: float = 5.0
    meta: Dict = field(default_factory=dict)
    flag: object = None
    log_every: int = 500
    n_seeds: int = 0  # the run's seeds: a batch of fewer saves its finished state (another may be cut)
    owner: int = field(default_factory=os.getpid)  # the main process (a forked batch watches it)

    def path(self, seeds: Sequence[int]) -> Path:
        seeds = list(seeds)
        return Path(self.directory) / f"seeds_{seeds[0]}-{seeds[-1]}.safetensors"

    def keeps_finished(self, seeds: Sequence[int]) -> bool:
        """Whether a batch saves its state at the end of training too: where the run has other
        batches, whose interrupt would otherwise lose this one's finished work."""
        return len(seeds) < self.n_seeds

    @property
    def stopping(self) -> bool:
        """Whether a signal asked the run to stop (or, in a forked batch, its main process died)."""
        return bool(self.flag is not None and self.flag.value)

    @contextlib.contextmanager
    def batch_signals(self):
        """While a batch trains in a forked worker: its first SIGINT / SIGTERM sets the flag (the
        batch saves after its step), a second ends the process at once.  Outside a batch a worker
        keeps the default handling (a pool's terminate() ends an idle worker with SIGTERM)."""
        if os.getpid() == self.owner or self.flag is None:  # the main process: SignalGuard's
            yield
            return
        got = []

        def handle(signum, frame):
            got.append(signum)
            if len(got) == 1:
                if not self.flag.value:
                    self.flag.value = signum
                return
            _die_of(signum)

        previous = {sig: signal.signal(sig, handle) for sig in SIGNALS}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def stopper(self) -> Callable[[int], bool]:
        """Learner.fit's `stop`: True after a step that is a checkpoint's (or an interrupt's)."""
        deadline = time.monotonic() + 60 * self.every_minutes
        forked = os.getpid() != self.owner

        def stop(t: int) -> bool:
            if self.flag is not None and self.flag.value:
                return True
            if forked and os.getppid() != self.owner:  # the main process is gone: save and end
                self.flag.value = signal.SIGKILL
                return True
            if self.every_steps and t % self.every_steps == 0:
                return True
            return bool(self.every_minutes) and t % self.log_every == 0 and time.monotonic() >= deadline

        return stop

    # ------------------------------------------------------------------ files
    def save(self, seeds: Sequence[int], learner, step: int, robot_moves: torch.Tensor,
             noise: Optional[torch.Generator], train_seconds: float) -> Path:
        """Write a batch's state at `step` (atomically) -> its path."""
        Path(self.directory).mkdir(parents=True, exist_ok=True)
        tensors = dict(learner.state)  # (saved as they are: the file is written before the next step)
        tensors[PREFIX + "robot_moves"] = robot_moves
        if noise is not None:
            tensors[PREFIX + "noise_rng"] = noise.get_state()
        meta = {**self.meta, "seeds": list(seeds), "n_seeds": len(seeds), "step": int(step),
                "n_train": learner.n_train, "train_seconds": float(train_seconds)}
        path = self.path(seeds)
        checkpoint.save(path, tensors, meta)
        return path

    def load(self, seeds: Sequence[int], learner, noise: Optional[torch.Generator]):
        """A batch's saved state into `learner` (and `noise`) -> (step, robot moves [S], train
        seconds so far); (0, zeros, 0.0) where none is saved.  A state saved for these seeds by a
        run of another config is refused in one line."""
        path = self.path(seeds)
        if not path.is_file():
            return 0, torch.zeros(len(seeds), device=learner.device, dtype=learner.dtype), 0.0
        tensors, meta = checkpoint.load(path)
        check_same_run(meta, self.meta, path)
        if list(meta.get("seeds", [])) != list(seeds):
            raise CheckpointError(f"{path} holds seeds {meta.get('seeds')}, this batch trains {list(seeds)}")
        learner.load_state_dict({k: v for k, v in tensors.items() if not k.startswith(PREFIX)})
        if noise is not None and PREFIX + "noise_rng" in tensors:
            noise.set_state(tensors[PREFIX + "noise_rng"])
        moves = tensors[PREFIX + "robot_moves"].to(device=learner.device, dtype=learner.dtype)
        return int(meta["step"]), moves, float(meta.get("train_seconds", 0.0))


def saved_states(directory: Path) -> List[Dict]:
    """The batch states in `directory` -> [{path, seeds, step, n_train}], by first seed (unreadable files skipped)."""
    found = []
    for p in sorted(Path(directory).glob("seeds_*.safetensors")):
        try:
            _, meta = checkpoint.load(p)
        except CheckpointError:
            continue
        found.append({"path": p, "seeds": meta["seeds"], "step": meta["step"], "n_train": meta["n_train"]})
    return sorted(found, key=lambda s: s["seeds"][0])


# what may differ between a run and its resume (no number depends on it)
FREE_KEYS = ("resume", "checkpoint", "log", "threads", "workers", "eval")


def check_same_run(saved: Mapping, current: Mapping, path) -> None:
    """Refuse a state whose run's config differs from this one's in a key that changes numbers:
    one line naming the first such key."""
    a, b = dict(saved.get("config", {})), dict(current.get("config", {}))
    for key in sorted(set(a) | set(b)):
        if key in FREE_KEYS:
            continue
        if a.get(key) != b.get(key):
            where = _first_difference(a.get(key), b.get(key), key)
            raise CheckpointError(f"{path} was saved by a run with another {where}: resume with the same overrides")
    if saved.get("plant") != current.get("plant"):
        raise CheckpointError(f"{path} was saved by a run on another plant (fingerprint {saved.get('plant')}, "
                              f"this run's is {current.get('plant')})")


def _first_difference(a, b, key: str) -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{key}.{k}")
    return f"{key} ({a!r}, this run: {b!r})"


# ---------------------------------------------------------------------------------- signals
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _die_of(signum: int) -> None:
    """End this process as the signal's default action does."""
    signal.signal(signum, signal.SIG_DFL)
    os.kill(os.getpid(), signum)


def preemption_signal() -> Optional[int]:
    """The signal a submitit job is warned with before preemption or timeout (its handler is
    installed when the job starts; SUBMITIT_PREEMPT_SIGNAL, default USR2); None outside one."""
    name = os.environ.get("SUBMITIT_PREEMPT_SIGNAL", "USR2")
    sig = getattr(signal, "SIG" + name.upper().removeprefix("SIG"), None)
    return sig if sig is not None and callable(signal.getsignal(sig)) else None


class SignalGuard:
    """SIGINT, SIGTERM and a submitit job's preemption signal, while `with SignalGuard(flag) as g:`.

    During `with g.training():` the first signal sets `flag` (the batches stop after their step
    and save their state) and a second SIGINT / SIGTERM raises Interrupted at once; elsewhere a
    signal raises Interrupted where the main process is.  The preemption signal is then handed to
    the handler submitit installed (`g.hand_over()`: it checkpoints the job, requeues it and exits)."""

    def __init__(self, flag):
        self.flag = flag
        self.owner = os.getpid()  # a forked child inherits the handler: it keeps the default there
        self.in_training = False
        self.preempt = preemption_signal()
        self.previous: Dict[int, object] = {}

    def __enter__(self) -> "SignalGuard":
        for sig in SIGNALS + ((self.preempt,) if self.preempt else ()):
            self.previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)

    @contextlib.contextmanager
    def training(self):
        self.in_training = True
        try:
            yield
        finally:
            self.in_training = False

    def _handle(self, signum, frame) -> None:
        if os.getpid() != self.owner:  # a worker process (its batches: Checkpoints.batch_signals)
            if signum == self.preempt:  # the main process hands it to submitit
                return
            previous = self.previous.get(signum)
            if signum == signal.SIGTERM:  # a pool's terminate() (whatever a launcher made of it)
                _die_of(signum)
            elif callable(previous):
                previous(signum, frame)
            elif previous != signal.SIG_IGN:
                _die_of(signum)
            return
        if self.in_training and not self.flag.value:
            self.flag.value = signum
            return
        if signum == self.preempt and not self.in_training:
            self.flag.value = signum
            self.hand_over()
        raise Interrupted(signum)

    @property
    def preempted(self) -> bool:
        return bool(self.preempt) and self.flag.value == self.preempt

    def hand_over(self) -> None:
        """A submitit job's preemption: call the handler submitit installed (requeue, exit)."""
        handler = self.previous.get(self.preempt)
        if callable(handler):
            handler(self.preempt, None)
