"""The training step through torch.compile (inductor), on torch's public API only.

A learner's `step` is one tensor program with no host sync and shapes fixed between the host-side
checks of `prepare_chunk` (bank capacity, the slot window), so it compiles with fullgraph=True.
Dynamo guards on the inputs' shapes; a new shape is a recompile, or (`dynamic`) one graph with
symbolic sizes serves every later shape.  Inductor's own caches (FX graph cache, on by default;
TORCHINDUCTOR_CACHE_DIR moves them) keep compiled graphs across runs.

`StepRunner` calls the compiled step and books the seconds of the calls that compiled (the first
call under a shape key) and of setting the compiler up as compile seconds, apart from the
training time.  Where the platform has no compiler (no C++ compiler for the CPU, no triton for
CUDA), or the compiler fails on the step, it says so in one line and runs the eager step.

Every torch compiler knob this package sets is set in `_configure`, here.
"""
from __future__ import annotations

import functools
import getpass
import hashlib
import importlib.util
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Hashable, Optional

import torch

from ..errors import ConfigError

# Inductor inlines a pointwise value into every consumer until it has been read by more than
# 30 ops; the plant's forward kinematics (every joint reads all of the last joint's output) then
# grows kernels whose code is exponential in the joints.  Materialising after 4 reads keeps the
# kernels small (compile time) at the same per-step time.  A documented inductor option.
INDUCTOR_OPTIONS = {"realize_opcount_threshold": 4}
# The CPU graph's wrapper in C++ instead of Python (a documented inductor option): the step calls
# dozens of small kernels, and the Python wrapper's per-kernel cost was most of a 10-seed step
# (sc, late in training: 1.39 -> 0.77 ms a step; kernels and numbers unchanged).  GPUs: defaults.
# Scalar CPU kernels (cpp.simdlen 0: no vector ISA): inductor runs a kernel's last few elements
# in a scalar loop beside its vector body where masks are many, and the two round differently
# (vector and scalar sin, exp, sums), so the rows a seed has in its batch chose its arithmetic
# and a seed's network depended on its batch-mates.  Scalar, every element takes one formulation
# (a 10-seed sc step 0.90 -> 1.09 ms; a cold compile about a third shorter).
CPU_OPTIONS = {"cpp_wrapper": True, "cpp.simdlen": 0}
RECOMPILE_LIMIT = 64  # shapes one step may be compiled for in a process (dynamo's default is 8)
COMPILE_SETTINGS = ("true", "false", "auto")
# training steps per compiled call where the learner does not look ahead: k steps in one graph
# pay the per-call cost of entering compiled code once (opt-in: k graphs of the step to compile)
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


# compile=auto on a cold cache compiles only runs at least this long: compiling sc's graphs costs
# about as much as 60,000 eager one-seed steps on a 2-core CPU, so a shorter run is faster eager
# (docs/performance.md); with a warm cache it compiles every run of AUTO_MIN_STEPS and more
AUTO_COLD_MIN_STEPS = 200_000
AUTO_MIN_STEPS = 20_000


def resolve_compile(value, device, n_steps: int, warm: bool = False) -> bool:
    """Whether to compile a run of n_steps training steps on `device`: compile=true|false as
    given; auto where inductor can compile for the device and either `warm` (the compile ledger
    holds this job: inductor's cache has its graphs) and n_steps >= AUTO_MIN_STEPS, or n_steps >=
    AUTO_COLD_MIN_STEPS (a run long enough to repay a cold compile)."""
    setting = compile_setting(value)
    if setting != "auto":
        return setting == "true"
    long_enough = n_steps >= (AUTO_MIN_STEPS if warm else AUTO_COLD_MIN_STEPS)
    return long_enough and compile_support(device) is None


def inductor_cache_dir() -> str:
    """Where inductor keeps its caches: TORCHINDUCTOR_CACHE_DIR, else its documented default
    /tmp/torchinductor_<user> (the temporary directory, the login name)."""
    env = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if env:
        return env
    try:
        user = getpass.getuser()
    except Exception:  # no login name (a container's numeric user)
        user = str(os.getuid()) if hasattr(os, "getuid") else "user"
    return os.path.join(tempfile.gettempdir(), "torchinductor_" + re.sub(r"[\\/:*?\"<>|]", "_", user))


class CompileLedger:
    """The jobs whose compiled graphs inductor's cache holds: a file per job (its key, with torch's
    version and this package's sources) in the cache directory itself, so that an emptied or
    another cache is cold.  `record` after a batch trained compiled; `holds` is compile=auto's test."""

    def __init__(self, directory: str):
        self.directory = directory

    @classmethod
    def default(cls) -> "CompileLedger":
        return cls(os.path.join(inductor_cache_dir(), "vmc_torch_ledger"))

    def path(self, key: str) -> str:
        text = repr((torch.__version__, _package_digest(), key))
        return os.path.join(self.directory, hashlib.sha256(text.encode()).hexdigest()[:32] + ".json")

    def holds(self, key: str) -> bool:
        return os.path.exists(self.path(key))

    def record(self, key: str) -> None:
        """Enter `key` (atomically; a read-only or full disk records nothing and says so)."""
        path = self.path(key)
        try:
            os.makedirs(self.directory, exist_ok=True)
            tmp = f"{path}.{os.getpid()}.tmp"
            with open(tmp, "w") as f:
                json.dump({"key": key, "torch": torch.__version__}, f)
            os.replace(tmp, path)
        except OSError as err:
            _warn(f"compile: the compile ledger was not written ({err}); compile=auto will not know this job is cached")


@functools.lru_cache(maxsize=None)
def _package_digest() -> str:
    """sha256 over this package's Python sources (an edit may change a graph)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


def compile_support(device) -> Optional[str]:
    """None where inductor can compile for `device`, else why it cannot (one line)."""
    dev = torch.device(device)
    if dev.type == "cpu":
        cxx = os.environ.get("CXX") or "g++"  # what inductor's CPU backend calls (its documented default)
        return None if shutil.which(cxx) else f"no C++ compiler {cxx!r} on PATH for inductor's CPU backend"
    if dev.type == "cuda":
        return None if importlib.util.find_spec("triton") else "triton is not installed (inductor's GPU backend)"
    return f"torch.compile is not set up for device type {dev.type!r} here"


def compile_in_process() -> None:
    """For a forked worker: inductor compiles in this process instead of through its pool of
    compile subprocesses, which a fork inherits broken from a parent that already compiled (the
    worker then waits on it forever)."""
    import torch._inductor.config as inductor_config

    inductor_config.compile_threads = 1


def _configure() -> None:
    """The compiler knobs this package sets (documented config of dynamo and inductor)."""
    import warnings

    import torch._dynamo.config as dynamo_config

    # torch 2.13's own inductor lowering calls a deprecated helper of its own (not our code)
    warnings.filterwarnings("ignore", message=r"`torch\._prims_common\.check` is deprecated", category=FutureWarning)
    for name in ("recompile_limit", "cache_size_limit"):
        if hasattr(dynamo_config, name) and getattr(dynamo_config, name) < RECOMPILE_LIMIT:
            setattr(dynamo_config, name, RECOMPILE_LIMIT)


def compile_function(fn: Callable, device, fallback: str, log=None, backend: str = "inductor",
                     dynamic: Optional[bool] = False) -> Optional[Callable]:
    """fn through torch.compile(fullgraph=True) with this package's inductor options, or None,
    after one line `compile=true: <why>; <fallback>`, where inductor cannot compile for `device`.
    backend: another torch.compile backend (tests trace with "aot_eager"); dynamic: torch.compile's
    (False: a graph per shape; None: a second shape makes the changed sizes symbolic)."""
    options = None
    if backend == "inductor":
        why = compile_support(device)
        if why is not None:
            (log or _warn)(f"compile=true: {why}; {fallback}")
            return None
        options = dict(INDUCTOR_OPTIONS, **(CPU_OPTIONS if torch.device(device).type == "cpu" else {}))
    _configure()
    return torch.compile(fn, fullgraph=True, dynamic=dynamic, backend=backend, options=options)


class StepRunner:
    """step(t, u_t, theta_t, plant, **streams), compiled or eager.

    key(): the learner's shape key (what the compiled graph depends on besides the inputs'
    shapes); the first call under a key not seen before is timed into `compile_seconds`.  A
    compiler failure on such a call (the step itself runs eagerly without error) is reported in
    one line and the run goes on eagerly: a compiled call that fails has not run, so the state
    is as it was."""

    def __init__(self, step: Callable, key: Callable[[], Hashable], compile: bool, device, log=None,
                 sync_check: bool = False, backend: str = "inductor", dynamic: Optional[bool] = False):
        self.sync_check = sync_check and torch.device(device).type == "cuda"  # a host sync in a step raises
        self.eager = step
        self.key = key
        self.compile_seconds = 0.0
        self.compiles = 0
        self._seen = set()
        self.fn = step
        self.compiled = False
        self._log = log or _warn
        if compile:
            t0 = time.perf_counter()
            fn = compile_function(step, device, "training runs the eager step", log, backend=backend, dynamic=dynamic)
            if fn is not None:
                self.fn, self.compiled = fn, True
                self.compile_seconds += time.perf_counter() - t0

    def __call__(self, *args, **kwargs):
        if not self.sync_check:
            return self._call(*args, **kwargs)
        torch.cuda.set_sync_debug_mode("error")
        try:
            return self._call(*args, **kwargs)
        finally:
            torch.cuda.set_sync_debug_mode("default")

    def _call(self, *args, **kwargs):
        if not self.compiled:
            return self.eager(*args, **kwargs)
        key = self.key()
        if key in self._seen:
            return self.fn(*args, **kwargs)
        t0 = time.perf_counter()
        try:
            out = self.fn(*args, **kwargs)
        except Exception as err:
            out = self.eager(*args, **kwargs)  # the step's own error raises here, as it would eagerly
            self._log(f"compile=true: torch.compile failed ({type(err).__name__}: {_first_line(err)}); "
                      "training runs the eager step")
            self.compiled, self.fn = False, self.eager
            return out
        self.compile_seconds += time.perf_counter() - t0
        self.compiles += 1
        self._seen.add(key)
        return out


def _first_line(err: Exception) -> str:
    """The first line of an error's message ('' where it has none)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else ""


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr)
