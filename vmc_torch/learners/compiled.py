"""The training step compiled with torch.compile (inductor), one graph per set of shapes.

A learner's `step` is one tensor program with no host sync and shapes fixed between the host-side
checks of `prepare_chunk` (bank capacity, the slot window, the ksom neighbourhood window), so it
compiles with fullgraph=True, dynamic=False; a new shape recompiles once (guards on the shapes).
Inductor's FX graph cache (on by default; TORCHINDUCTOR_CACHE_DIR moves it) keeps the compiled
graphs across runs, so a second run with the same shapes pays only tracing and loading.

`StepRunner` calls the compiled step and books the seconds of the calls that compiled (the
first call after a shape change that was not seen before) as compile seconds, apart from the
training time.  Where the platform has no compiler (no C++ compiler for the CPU, no triton for
CUDA) it says so in one line and runs the eager step.

Inside `StepRunner.loop()` a call under a shape key already run checks only the guards that tell
the cached graphs apart (dynamo's skip_guard_eval_unsafe stance: every input tensor's dtype, shape
and strides, and whatever guard failed when a graph was added); the first call under a key checks
all ~700 (the learner's and the plant's attributes, the options, the modules' functions too).
Within a fit only the key can change what the skipped ones read (the learner, the plant and the
options stay as they are), so they would all pass; they cost ~6 % of a one-seed sc step on a
2-core CPU (scripts/bench_step.py --guards both).
"""
from __future__ import annotations

import contextlib
import importlib
import inspect
import logging
import sys
import time
from typing import Callable, Dict, Hashable, Optional

import torch

from ..errors import ConfigError

# torch.compiler.set_stance(skip_guard_eval_unsafe=...) is torch >= 2.7's; older: every guard, always
_SET_STANCE = getattr(torch.compiler, "set_stance", None)
_CAN_SKIP_GUARDS = _SET_STANCE is not None and "skip_guard_eval_unsafe" in inspect.signature(_SET_STANCE).parameters

# Inductor inlines a pointwise value into every consumer until it has been read by more than
# 30 ops; the plant's forward kinematics chain (every joint reads all of the last joint's output)
# then grows kernels whose code is exponential in the joints: compiling sc took ~130 s on this
# 2-core CPU and its codegen dominated.  Materialising after 4 ops compiles it in ~60 s, with
# the same per-step time (measured, scripts/bench_train.py).
INDUCTOR_OPTIONS = {"realize_opcount_threshold": 4}
# on a CPU the graph's wrapper in C++, not Python: ~7 % off sc's step (10 seeds, measured; the
# step calls ~40 kernels), ~3 s more to compile a graph (GPUs: left to inductor's defaults);
# memory_planning: the step's ~120 intermediate buffers carved from one allocation instead of a
# malloc each, ~4 % off sc's step (1 and 10 seeds, side by side), the same numbers bit for bit
CPU_OPTIONS = {"cpp_wrapper": True, "memory_planning": True}
RECOMPILE_LIMIT = 64  # shapes one step may be compiled for in a process (dynamo's default is 8)
# compile=auto compiles runs of at least this many steps: compiling sc's shapes for one seed takes
# ~58 s on this 2-core CPU with a cold cache (seconds once inductor's cache holds them) and saves
# ~1.9 ms a step (README speed): a win from the second run on, about even on the first; shorter
# runs stay eager
AUTO_MIN_STEPS = 20_000
COMPILE_SETTINGS = ("true", "false", "auto")
# training steps per compiled call where the learner does not look ahead (fewer than
# LOOKAHEAD_MIN_SEEDS seeds a process): entering compiled code (dynamo's frame, the graph's inputs
# and outputs) costs ~0.1-0.25 ms a call on a 2-core CPU, a third of a one-seed sc step, and k
# steps in one graph pay it once.  One seed, 50,000 samples, Intel Xeon: k = 4 trains in 12-16 s
# instead of 17-21 s, but its graphs compile in 664 s cold (108 s) and 24-34 s warm (9-12 s), so
# it pays only on runs of some 200,000 steps and more with a warm cache: opt-in
STEPS_PER_CALL = 1


def check_steps_per_call(value) -> int:
    """steps_per_call as an int >= 1 (0: STEPS_PER_CALL), one line otherwise."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"steps_per_call must be an integer >= 1 (0: the default, {STEPS_PER_CALL}), got {value!r}")
    return value or STEPS_PER_CALL


def compile_setting(value, name: str = "compile") -> str:
    """The option `name` as one of true | false | auto (bools and their strings accepted)."""
    text = str(value).strip().lower()
    if text not in COMPILE_SETTINGS:
        raise ConfigError(f"{name} must be one of {' | '.join(COMPILE_SETTINGS)}, got {value!r}")
    return text


def resolve_compile(value, device, n_steps: int) -> bool:
    """Whether to compile a run of n_steps training steps on `device`: compile=true|false as
    given; auto where inductor can compile for the device and the run has AUTO_MIN_STEPS steps."""
    setting = compile_setting(value)
    if setting != "auto":
        return setting == "true"
    return n_steps >= AUTO_MIN_STEPS and compile_support(device) is None


def compile_support(device) -> Optional[str]:
    """None where inductor can compile for `device`, else why it cannot (one line)."""
    dev = torch.device(device)
    try:
        importlib.import_module("torch._inductor")
    except Exception as err:  # pragma: no cover - a torch build without inductor
        return f"torch inductor is not available ({err})"
    if dev.type == "cpu":
        try:
            from torch._inductor.cpp_builder import get_cpp_compiler

            get_cpp_compiler()
        except Exception as err:
            return f"no C++ compiler for inductor's CPU backend ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})"
        return None
    if dev.type == "cuda":
        from torch.utils._triton import has_triton

        return None if has_triton() else "triton is not installed (inductor's GPU backend)"
    return f"torch.compile is not set up for device type {dev.type!r} here"


def compile_in_process() -> None:
    """For a forked worker: inductor compiles in this process instead of through its pool of
    compile subprocesses, which a fork inherits broken from a parent that already compiled (the
    worker then waits on it forever)."""
    import torch._inductor.config as iconf

    iconf.compile_threads = 1


def _drop_proxy_executor_notes(record) -> bool:
    return "using proxy executor as fallback" not in record.getMessage()


def _configure() -> None:
    import warnings

    import torch._dynamo.config as dconf

    from ..linalg import register_compile_ops

    register_compile_ops()

    # torch 2.13's own inductor lowering calls a deprecated helper of its own (not our code)
    warnings.filterwarnings("ignore", message=r"`torch\._prims_common\.check` is deprecated", category=FutureWarning)
    # cpp_wrapper: LAPACK calls with no C shim (cholesky_ex, one seed's RLS solve) run through
    # inductor's proxy executor, which it logs as a warning per graph; nothing to act on
    logging.getLogger("torch._inductor.ir").addFilter(_drop_proxy_executor_notes)

    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(dconf, name) and getattr(dconf, name) < RECOMPILE_LIMIT:
            setattr(dconf, name, RECOMPILE_LIMIT)


def compile_function(fn: Callable, device, fallback: str, log=None, backend: str = "inductor") -> Optional[Callable]:
    """fn through torch.compile(fullgraph=True, dynamic=False) with this package's inductor options,
    or None, after one line `compile=true: <why>; <fallback>`, where inductor cannot compile for
    `device`.  backend: another torch.compile backend (tests trace with "aot_eager")."""
    options = None
    if backend == "inductor":
        why = compile_support(device)
        if why is not None:
            (log or _warn)(f"compile=true: {why}; {fallback}")
            return None
        options = {**INDUCTOR_OPTIONS, **(CPU_OPTIONS if torch.device(device).type == "cpu" else {})}
    _configure()
    return torch.compile(fn, fullgraph=True, dynamic=False, backend=backend, options=options)


class StepRunner:
    """step(t, u_t, theta_t, plant, **streams), compiled or eager.

    key(): the learner's shape key (what the compiled graph depends on besides the inputs'
    shapes); a call under a key not seen before is timed into `compile_seconds`, and checks every
    guard (in `loop()` the others check only the guards that tell the graphs apart).
    skip_guards=False: every call checks every guard."""

    def __init__(self, step: Callable, key: Callable[[], Hashable], compile: bool, device, log=None,
                 sync_check: bool = False, skip_guards: bool = True):
        self.sync_check = sync_check and torch.device(device).type == "cuda"  # a host sync in a step raises
        self.eager = step
        self.key = key
        self.compile_seconds = 0.0
        self.compiles = 0
        self._seen = set()
        self.fn = step
        self.compiled = False
        if compile:
            fn = compile_function(step, device, "training runs the eager step", log)
            if fn is not None:
                self.fn, self.compiled = fn, True
        self._log = log or _warn
        self.skip_guards = skip_guards and _CAN_SKIP_GUARDS

    def _stance(self, skip: bool):
        if not (self.compiled and self.skip_guards):
            return contextlib.nullcontext()
        return _SET_STANCE("default", skip_guard_eval_unsafe=skip)

    def loop(self):
        """The scope of a run of steps (fit's loop; a context manager): no compiled code but the
        step's may run inside it, except under `paused()`."""
        return self._stance(True)

    def paused(self):
        """Inside `loop()`: for code other than the step (a callback), every guard checked."""
        return self._stance(False)

    def __call__(self, *args, **kwargs) -> Dict[str, torch.Tensor]:
        if not self.sync_check:
            return self._call(*args, **kwargs)
        torch.cuda.set_sync_debug_mode("error")
        try:
            return self._call(*args, **kwargs)
        finally:
            torch.cuda.set_sync_debug_mode("default")

    def _call(self, *args, **kwargs) -> Dict[str, torch.Tensor]:
        if not self.compiled:
            return self.eager(*args, **kwargs)
        key = self.key()
        if key in self._seen:
            return self.fn(*args, **kwargs)
        t0 = time.perf_counter()
        try:
            with self._stance(False):  # a new key: every guard
                out = self.fn(*args, **kwargs)
        except Exception as err:  # the backend failed to build: no state was touched yet
            if not _compile_failure(err):
                raise
            self._log(f"compile=true: torch.compile failed ({type(err).__name__}: "
                      f"{str(err).strip().splitlines()[0] if str(err).strip() else ''}); training runs the eager step")
            self.compiled = False
            self.fn = self.eager
            return self.eager(*args, **kwargs)
        self.compile_seconds += time.perf_counter() - t0
        self.compiles += 1
        self._seen.add(key)
        return out


def _compile_failure(err: Exception) -> bool:
    """A failure of the compiler itself (not an error of the step's own checks)."""
    try:
        from torch._dynamo.exc import BackendCompilerFailed, InternalTorchDynamoError
    except Exception:  # pragma: no cover
        return False
    return isinstance(err, (BackendCompilerFailed, InternalTorchDynamoError))


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr)
