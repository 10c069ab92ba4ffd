"""The training step compiled with torch.compile (inductor), one graph per set of shapes.

A learner's `step` is one tensor program with no host sync and shapes fixed between the host-side
checks of `prepare_chunk` (bank capacity, the slot window, the ksom neighbourhood window), so it
compiles with fullgraph=True, dynamic=False; a new shape recompiles once (guards on the shapes).
Inductor's FX graph cache (on by default; TORCHINDUCTOR_CACHE_DIR moves it) keeps the compiled
graphs across runs, so a second run with the same shapes pays only tracing and loading.

`StepRunner` calls the compiled step and books the seconds of the calls that compiled (the
first call after a shape change that was not seen before) and of setting the compiler up (its
import, once a process) as compile seconds, apart from the training time.  Where the platform
has no compiler (no C++ compiler for the CPU, no triton for CUDA) it says so in one line and runs
the eager step.

Inside `StepRunner.loop()` a call under a shape key already run checks only the guards that tell
the cached graphs apart (dynamo's skip_guard_eval_unsafe stance: every input tensor's dtype, shape
and strides, and whatever guard failed when a graph was added); the first call under a key checks
all ~700 (the learner's and the plant's attributes, the options, the modules' functions too).
Within a fit only the key can change what the skipped ones read (the learner, the plant and the
options stay as they are), so they would all pass; they cost ~6 % of a one-seed sc step on a
2-core CPU (scripts/bench_step.py --guards both).

Inside `loop()`, too, a key's later calls skip dynamo altogether (`DirectCalls`): the first call
under a key runs through dynamo, and a backend around inductor's (`GraphCapture`) shows which
tensors the graph took (the step's arguments, the learner's state and tensor attributes, constants
such as the plant's) and which of its outputs the step returned or stored in the state; the later
calls build the same arguments and call the graph itself. Dynamo's frame (building ~27 inputs from
attributes, the skipped guards, the outputs' bytecode) cost ~0.2 ms a call, a third of a one-seed sc
step on a 2-core CPU. A step that changes anything else (an attribute, a container, the plant) is
not replayed: dynamo runs it every call.

Across runs, a key's step is kept whole on disk (`StepStore`, torch's aot_compile): dynamo's
bytecode and guards with inductor's kernels, so that a later run loads it (~0.3 s) instead of
tracing it again (~5 s a graph for sc with a warm inductor cache, dynamo's tracing most of it); a
loaded step checks its saved guards on its first call and is replayed as above; it is kept for the
sources of the modules its trace went through, so an edit of one of them is a miss. A miss
compiles without inductor's FX graph cache (aot_compile bundles the kernels), as on a cold cache.
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import hashlib
import importlib
import inspect
import json
import logging
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Hashable, List, Optional, Tuple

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
# malloc each, ~4 % off sc's step (1 and 10 seeds, side by side), the same numbers bit for bit;
# enable_loop_tail_vec off: a loop's tail (a row's last 6 of 14 RLS features, its 6 joints, 4 px)
# as scalar code, not a masked vector, which AVX2 loads and stores through a memcpy into a
# buffer: a 10-seed sc step 0.86-0.92 -> 0.70-0.75 ms, one seed about the same (scripts/bench_step.py)
CPU_OPTIONS = {"cpp_wrapper": True, "memory_planning": True, "cpp.enable_loop_tail_vec": False}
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
# it pays only on runs of some 200,000 steps and more with a warm cache: opt-in (with
# DIRECT_CALLS: 13.6-14.1 s against 16.5-17.0 s, compile 27-28 s against 10-11 s warm)
STEPS_PER_CALL = 1
# fit calls a shape key's graph without dynamo after its first call (DirectCalls); False: every
# call through dynamo (bit for bit the same results; 0.15-0.2 ms a call slower on a 2-core Xeon:
# sc one seed 21.5-22.4 s instead of 13.0-14.8 s, 20 seeds 48.0-51.8 s instead of 43.8-46.3 s)
DIRECT_CALLS = True
# precompiled steps (`StepStore`): a shape key's traced and compiled step saved to disk by torch's
# aot_compile and loaded by later runs instead of traced again (dynamo's tracing was ~85 % of a
# warm compile). VMC_TORCH_PRECOMPILE=0 turns it off; a path: the store's directory (default:
# vmc_torch_steps in inductor's cache directory). CPU only (not measured on a GPU).
PRECOMPILE_ENV = "VMC_TORCH_PRECOMPILE"
PRECOMPILE_DEVICES = ("cpu",)
RESTARTS = 3  # aot_compile tries again after dynamo restarts its analysis, up to this many times
UNLOADABLE = "unloadable"  # in a key's folder: its saved step did not load (StepStore.compile)
KEEP_VERSIONS = 4  # artifacts a key's folder keeps (one per version of the traced sources): the least recently used go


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


def inductor_options(device) -> dict:
    """This package's inductor options for `device` (compile_function's and the step store's)."""
    return {**INDUCTOR_OPTIONS, **(CPU_OPTIONS if torch.device(device).type == "cpu" else {})}


def compile_function(fn: Callable, device, fallback: str, log=None, backend: str = "inductor",
                     capture: bool = False) -> Optional[Callable]:
    """fn through torch.compile(fullgraph=True, dynamic=False) with this package's inductor options,
    or None, after one line `compile=true: <why>; <fallback>`, where inductor cannot compile for
    `device`.  backend: another torch.compile backend (tests trace with "aot_eager"); capture:
    through the GraphCapture of that backend and options (StepRunner's direct calls)."""
    options = None
    if backend == "inductor":
        why = compile_support(device)
        if why is not None:
            (log or _warn)(f"compile=true: {why}; {fallback}")
            return None
        options = inductor_options(device)
    _configure()
    if capture:
        backend, options = GraphCapture.around(backend, options), None
    return torch.compile(fn, fullgraph=True, dynamic=False, backend=backend, options=options)


@contextlib.contextmanager
def frozen_gc():
    """Inside: the objects alive at entry, and at each call of the function it yields, are out of
    the cyclic garbage collector's sight (gc.freeze), so a full collection walks only what was made
    since; all are given back at the end (gc.unfreeze).  A compiled step compiles its graphs on
    their first calls, inside `StepRunner.loop()`, and dynamo and inductor then keep some 800,000
    objects that each later full collection walked (~0.25 s on a 2-core CPU; 4 of them inside a
    10-seed shard's steps, 3 inside its compiles); the steps themselves make no cycles.  Left as it
    is where the caller froze objects already (we would give theirs back too)."""
    if gc.get_freeze_count():
        yield lambda: None
        return
    gc.freeze()
    try:
        yield gc.freeze
    finally:
        gc.unfreeze()


class GraphCapture:
    """A torch.compile backend around another (inductor with `options`, or any named backend):
    each graph it compiles is returned wrapped, so that every call leaves (graph, its arguments,
    its outputs) in `GraphCapture.last` (one slot per process: compiled calls do not overlap).
    `around` gives one instance per backend and options, so that dynamo's cache, which holds a
    graph for the backend object it was compiled with, serves every fit of a process (a new
    instance per fit would trace the step again)."""

    last: Optional[Tuple[Callable, tuple, Any]] = None
    _instances: Dict[Hashable, "GraphCapture"] = {}

    def __init__(self, inner: Callable):
        self.inner = inner

    @classmethod
    def around(cls, backend, options: Optional[dict] = None) -> "GraphCapture":
        key = (backend if isinstance(backend, str) else id(backend), tuple(sorted((options or {}).items())))
        if key not in cls._instances:
            if backend == "inductor":
                from torch._inductor.compile_fx import compile_fx

                inner = functools.partial(compile_fx, config_patches=dict(options or {}))
            else:
                inner = torch._dynamo.lookup_backend(backend) if isinstance(backend, str) else backend
            cls._instances[key] = cls(inner)
        return cls._instances[key]

    def __call__(self, gm, example_inputs):
        graph = self.inner(gm, example_inputs)

        def call(*args):
            outs = graph(*args)
            GraphCapture.last = (graph, args, outs)
            return outs

        return call


@dataclass
class _Replay:
    """One shape key's graph and where each of its arguments comes from: ("arg", i), ("kwarg",
    name) of the call, ("state", key) and ("attr", name) of the learner, or ("const", tensor);
    state_out: (key, output) the step stored in the state; returned: (name, output)."""

    graph: Callable
    sources: List[Tuple[str, Any]]
    state_out: List[Tuple[str, int]]
    returned: List[Tuple[str, int]]


class DirectCalls:
    """The graphs of a learner's compiled step, called without dynamo (module docstring).

    A key's replay is recorded from a call through dynamo (`before` that call, `record` after),
    only where the step's effects are all visible to the graph: its arguments are tensors, each
    from one place; its return value is a dict of the graph's outputs; it rebinds nothing but
    state entries, to outputs; the learner's other attributes, its containers and the plant are
    as they were.  Otherwise the key is refused (None) and runs through dynamo."""

    def __init__(self, owner):
        self.owner = owner
        self.replays: Dict[Hashable, Optional[_Replay]] = {}
        self.calls = 0  # calls replayed

    def clear(self) -> None:
        self.replays.clear()

    def get(self, key) -> Optional[_Replay]:
        return self.replays.get(key)

    def before(self, args, kwargs):
        """What `record` compares with: the learner's and the call's non-tensor arguments' attributes."""
        GraphCapture.last = None
        owner = self.owner
        watched = [owner] + [a for a in (*args, *kwargs.values()) if not isinstance(a, torch.Tensor)]
        return dict(owner.state), [(obj, _shallow(obj), _containers(obj)) for obj in watched]

    def record(self, key, args, kwargs, out, before) -> None:
        state0, watched = before
        last, GraphCapture.last = GraphCapture.last, None
        self.replays[key] = self._replay(last, args, kwargs, out, state0, watched)

    def _replay(self, last, args, kwargs, out, state0, watched) -> Optional[_Replay]:
        if last is None or not isinstance(out, dict):
            return None
        graph, graph_args, outs = last
        state = self.owner.state
        if set(state) != set(state0) or not isinstance(outs, (tuple, list)):
            return None
        places = [(("arg", i), a) for i, a in enumerate(args) if isinstance(a, torch.Tensor)]
        places += [(("kwarg", k), v) for k, v in kwargs.items() if isinstance(v, torch.Tensor)]
        places += [(("state", k), v) for k, v in state0.items()]
        places += [(("attr", k), v) for k, v in watched[0][1].items() if isinstance(v, torch.Tensor)]
        sources = []
        for a in graph_args:
            hits = [where for where, v in places if v is a]
            if not isinstance(a, torch.Tensor) or len(hits) > 1:
                return None
            sources.append(hits[0] if hits else ("const", a))
        output = {id(o): j for j, o in enumerate(outs)}
        state_out = [(k, output.get(id(state[k]))) for k in state if state[k] is not state0[k]]
        returned = [(name, output.get(id(v))) for name, v in out.items()]
        if any(j is None for _, j in state_out + returned):
            return None
        for obj, attrs, containers in watched:
            now = _shallow(obj)
            if now.keys() != attrs.keys() or any(now[k] is not v for k, v in attrs.items()) \
                    or _containers(obj) != containers:
                return None
        return _Replay(graph, sources, state_out, returned)

    def __call__(self, replay: _Replay, args, kwargs) -> Dict[str, torch.Tensor]:
        state, owner = self.owner.state, self.owner
        graph_args = [args[w] if kind == "arg" else kwargs[w] if kind == "kwarg" else state[w] if kind == "state"
                      else getattr(owner, w) if kind == "attr" else w for kind, w in replay.sources]
        outs = replay.graph(*graph_args)
        for k, j in replay.state_out:
            state[k] = outs[j]
        self.calls += 1
        return {name: outs[j] for name, j in replay.returned}


def _shallow(obj) -> dict:
    return dict(vars(obj)) if hasattr(obj, "__dict__") else {}


def _containers(obj) -> dict:
    """obj's dict and list attributes but `state`, by their items' identity (a dict's keys and values)."""
    return {k: [(i, id(x)) for i, x in v.items()] if isinstance(v, dict) else [id(x) for x in v]
            for k, v in _shallow(obj).items() if isinstance(v, (dict, list)) and k != "state"}


class StepStore:
    """Precompiled steps on disk: the step traced and compiled once by torch's aot_compile (dynamo's
    bytecode, its guards, inductor's kernels, in one artifact) and loaded by later runs instead of
    traced again.

    A key's folder is named by a hash of what the graph may depend on that dynamo's saved guards
    leave out (guards on globals and on functions are not saved): torch, python, the CPU's vector
    ISA, the compiler's options, the learner's class, options and sizes, the shape key and every
    input's shape, dtype and strides.  In it each artifact is named by the source of the modules
    whose code the trace went through (dynamo's record of them), and loads only where those modules
    are what this process imported: an edit of another module keeps it, two versions of the code
    keep one each.  A loaded step checks its saved guards (the learner's, the plant's and the
    arguments' attributes) on its first call; if one fails it is compiled again and saved over.
    A folder keeps its KEEP_VERSIONS most recently used artifacts (`prune`, after each save).
    Only for learners and arguments whose classes are this package's own, torch's or builtins.  Any
    failure to save or load falls back to the ordinary compile: a store changes no result."""

    def __init__(self, directory):
        self.directory = directory
        self.loads = 0  # shape keys loaded from the store
        self.saves = 0  # shape keys compiled and saved

    @classmethod
    def default(cls, device) -> Optional["StepStore"]:
        """The store VMC_TORCH_PRECOMPILE names (unset: inductor's cache directory), or None where it
        is off, the device is not a CPU, or this torch has no aot_compile."""
        setting = os.environ.get(PRECOMPILE_ENV, "1").strip()
        if setting in ("0", "false", "off") or torch.device(device).type not in PRECOMPILE_DEVICES:
            return None
        if not hasattr(torch.compiler, "load_compiled_function"):
            return None
        if setting in ("", "1", "true", "on"):
            from torch._inductor.runtime.cache_dir_utils import cache_dir

            setting = os.path.join(cache_dir(), "vmc_torch_steps")
        return cls(setting)

    def path(self, step: Callable, key, args, kwargs, options: dict) -> Optional[str]:
        """The folder of this step's artifacts under `key`, or None where its code is not all ours."""
        owner = step.__self__
        if not all(_ours(x) for x in (owner, *args, *kwargs.values()) if not isinstance(x, torch.Tensor)):
            return None
        described = [
            torch.__version__, sys.version, platform.machine(),
            torch.backends.cpu.get_cpu_capability(), sorted(options.items()),
            f"{type(owner).__module__}.{type(owner).__qualname__}.{step.__name__}", key,
            [(k, repr(getattr(owner, k, None))) for k in OWNER_FIELDS],
            sorted((k, _meta(v)) for k, v in owner.state.items()),
            [_meta(a) for a in args], sorted((k, _meta(v)) for k, v in kwargs.items()),
        ]
        return os.path.join(self.directory, f"{type(owner).__name__}-{_digest(repr(described))[:32]}")

    def load(self, folder: str) -> Optional[Callable]:
        """The step saved in `folder` for the modules as this process has them, or None (none, or
        one this torch cannot load)."""
        for record in sorted(Path(folder).glob("*.json")) if os.path.isdir(folder) else []:
            try:
                sources = json.loads(record.read_text())
            except (OSError, ValueError):  # being written, or removed by another run's prune: the others may match
                continue
            if not all(_module_digest(m) == h for m, h in sources.items()):
                continue
            try:
                with open(record.with_suffix(".bin"), "rb") as f:
                    compiled = torch.compiler.load_compiled_function(f)
            except Exception:  # truncated, or from another torch: compile it again
                return None
            with contextlib.suppress(OSError):  # its last use, which `prune` keeps by (a read-only store: none)
                os.utime(record)
            return compiled
        return None

    @staticmethod
    def prune(folder: str, keep: int = KEEP_VERSIONS) -> int:
        """Remove all but the `keep` most recently used artifacts of `folder` (each edit of a traced
        module saves a new one) -> how many were removed."""
        records = sorted(Path(folder).glob("*.json"), key=_last_used, reverse=True)
        for record in records[keep:]:
            for path in (record.with_suffix(".bin"), record):
                with contextlib.suppress(OSError):
                    path.unlink()
        return max(0, len(records) - keep)

    def compile(self, step: Callable, args, kwargs, options: dict, folder: str) -> Callable:
        """aot_compile the step (unbound: the learner is its first argument) and save it in `folder`."""
        from torch._dynamo.exc import RestartAnalysis

        fn = torch.compile(step.__func__, fullgraph=True, dynamic=False, backend="inductor", options=options)
        for attempt in range(RESTARTS + 1):  # dynamo's own compile restarts its analysis; aot_compile raises
            try:
                compiled = fn.aot_compile(((step.__self__, *args), dict(kwargs)))
                break
            except RestartAnalysis:  # (e.g. a float it tensorified and must specialise: kept for the next try)
                if attempt == RESTARTS:
                    raise
        try:
            sources = {s.module: _digest(s.content) for s in compiled.source_info().inlined_sources}
            name = _digest(repr(sorted(sources.items())))[:32]
            os.makedirs(folder, exist_ok=True)
            compiled.save_compiled_function(os.path.join(folder, name + ".bin"))
            _atomic_write(os.path.join(folder, name + ".json"), json.dumps(sources, sort_keys=True))
        except Exception as err:  # a read-only or full disk: this run still has its compiled step
            _warn(f"compile: the compiled step was not saved in {folder} ({type(err).__name__}: {err})")
            return compiled
        if self.load(folder) is None:  # saved, but not in a form that loads (an attribute its guards cannot pickle):
            Path(folder, UNLOADABLE).touch()  # later runs compile this key as without a store
            _warn(f"compile: the compiled step does not load once saved ({folder}); later runs trace it as before")
        else:
            self.saves += 1
            self.prune(folder)
        return compiled

    @staticmethod
    def unloadable(folder: str) -> bool:
        """Whether an earlier run found this key's saved step unloadable (`compile`)."""
        return os.path.exists(os.path.join(folder, UNLOADABLE))


def _last_used(record: Path) -> float:
    try:
        return record.stat().st_mtime
    except OSError:  # removed meanwhile by another run
        return 0.0


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


@functools.lru_cache(maxsize=None)
def _module_digest(name: str) -> Optional[str]:
    """sha256 of the source of module `name` as imported in this process (None: not imported)."""
    module = sys.modules.get(name)
    try:
        return None if module is None else _digest(inspect.getsource(module))
    except (OSError, TypeError):
        return None


def _atomic_write(path: str, text: str) -> None:
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


# what of the learner names its step's file (with the shape key and the state's shapes): its
# other attributes are in the saved guards, and some (fit's counters) change between fits
OWNER_FIELDS = ("options", "n_seeds", "n_train", "n_joints", "dtype", "device", "capacity")


def _ours(obj, depth: int = 2) -> bool:
    """Whether obj's class and (to `depth`) those of its attributes are this package's, torch's or
    builtins: the code the store's hash covers."""
    module = type(obj).__module__ or ""
    if not (module == "builtins" or module.split(".")[0] in ("vmc_torch", "torch")):
        return False
    if depth == 0 or not hasattr(obj, "__dict__") or module == "builtins":
        return True
    return all(_ours(v, depth - 1) for v in vars(obj).values() if not isinstance(v, torch.Tensor))


def _meta(x):
    """A tensor's shape, strides, dtype and device; anything else: its type and scalar attributes."""
    if isinstance(x, torch.Tensor):
        return (tuple(x.shape), x.stride(), str(x.dtype), str(x.device))
    return (f"{type(x).__module__}.{type(x).__qualname__}", _scalars(x))


def _scalars(obj) -> list:
    """obj's attributes that are plain values (numbers, strings, tuples of them, dataclasses), by repr."""
    plain = (bool, int, float, str, type(None), torch.dtype, torch.device)
    out = []
    for k, v in sorted(_shallow(obj).items()):
        if isinstance(v, plain) or (isinstance(v, (tuple, list)) and all(isinstance(x, plain) for x in v)) \
                or dataclasses.is_dataclass(v):
            out.append((k, repr(v)))
    return out


class StepRunner:
    """step(t, u_t, theta_t, plant, **streams), compiled or eager.

    key(): the learner's shape key (what the compiled graph depends on besides the inputs'
    shapes); a call under a key not seen before is timed into `compile_seconds`, and checks every
    guard (in `loop()` the others check only the guards that tell the graphs apart, and a key's
    calls after its first one call its graph directly: `DirectCalls`, for a step bound to a
    learner; direct: None = DIRECT_CALLS).  skip_guards=False: every call checks every guard
    (and runs through dynamo).  precompile: None = `StepStore.default`, False: none, or a
    StepStore: where a step with direct calls saves and loads each key's compiled step."""

    def __init__(self, step: Callable, key: Callable[[], Hashable], compile: bool, device, log=None,
                 sync_check: bool = False, skip_guards: bool = True, direct: Optional[bool] = None,
                 precompile=None):
        self.sync_check = sync_check and torch.device(device).type == "cuda"  # a host sync in a step raises
        self.eager = step
        self.key = key
        self.compile_seconds = 0.0
        self.compiles = 0
        self._seen = set()
        self.fn = step
        self.compiled = False
        self.skip_guards = skip_guards and _CAN_SKIP_GUARDS
        owner = getattr(step, "__self__", None)
        direct = DIRECT_CALLS if direct is None else direct
        use_direct = direct and self.skip_guards and isinstance(getattr(owner, "state", None), dict)
        self.direct = DirectCalls(owner) if use_direct else None
        self._in_loop = False
        self._freeze: Optional[Callable[[], None]] = None  # inside loop(): frozen_gc's refreeze
        self.store: Optional[StepStore] = None
        self._precompiled: Dict[Hashable, Callable] = {}  # key -> its step from the store
        if compile:
            t0 = time.perf_counter()
            fn = compile_function(step, device, "training runs the eager step", log, capture=self.direct is not None)
            if fn is not None:  # the compiler's import and set-up (2.6 s once a process, 2-core CPU) are compile time too
                self.fn, self.compiled = fn, True
                self.compile_seconds += time.perf_counter() - t0
                if self.direct is not None and isinstance(precompile, StepStore):
                    self.store = precompile
                elif self.direct is not None and precompile is not False:
                    self.store = StepStore.default(device)
                self._options = inductor_options(device)
        self._log = log or _warn

    @property
    def direct_calls(self) -> int:
        """Calls that ran a key's graph without dynamo."""
        return self.direct.calls if self.direct else 0

    def _stance(self, skip: bool):
        if not (self.compiled and self.skip_guards):
            return contextlib.nullcontext()
        return _SET_STANCE("default", skip_guard_eval_unsafe=skip)

    @contextlib.contextmanager
    def loop(self):
        """The scope of a run of steps (fit's loop; a context manager): no compiled code but the
        step's may run inside it, except under `paused()`; nothing but the step changes the
        learner or the plant (the direct calls' replays are dropped when it ends).  The objects
        alive at its start and after each compile are out of the garbage collector's walks
        (`frozen_gc`)."""
        with self._stance(True), frozen_gc() as freeze:
            self._in_loop, self._freeze = True, freeze
            try:
                yield
            finally:
                self._in_loop, self._freeze = False, None
                if self.direct:
                    self.direct.clear()

    @contextlib.contextmanager
    def paused(self):
        """Inside `loop()`: for code other than the step (a callback), every guard checked; the
        next call of each key runs through dynamo again (the callback may change what it reads)."""
        if self.direct:
            self.direct.clear()
        with self._stance(False):
            yield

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
        direct = self.direct if self._in_loop else None
        if direct is not None:
            replay = direct.get(key)
            if replay is not None:
                return direct(replay, args, kwargs)
            if key in direct.replays:  # refused: dynamo every call
                direct = None
        before = direct.before(args, kwargs) if direct is not None else None
        if key in self._precompiled:  # (its replay refused: the store's step every call, guards checked)
            out = self._precompiled[key](self.eager.__self__, *args, **kwargs)
        elif key in self._seen:
            out = self.fn(*args, **kwargs)
        else:
            out = self._first_call(key, args, kwargs)
        if direct is not None and self.compiled:
            direct.record(key, args, kwargs, out, before)
        return out

    def _first_call(self, key, args, kwargs) -> Dict[str, torch.Tensor]:
        t0 = time.perf_counter()
        try:
            with self._stance(False):  # a new key: every guard
                out = self._from_store(key, args, kwargs) if self.store is not None else None
                if out is None:
                    out = self.fn(*args, **kwargs)
        except Exception as err:  # the backend failed to build: no state was touched yet
            if not _compile_failure(err):
                raise
            self._log(f"compile=true: torch.compile failed ({type(err).__name__}: {_first_line(err)}); "
                      "training runs the eager step")
            self.compiled = False
            self.fn = self.eager
            return self.eager(*args, **kwargs)
        self.compile_seconds += time.perf_counter() - t0
        self.compiles += 1
        self._seen.add(key)
        if self._freeze is not None:  # what the compile keeps: out of the collector's later walks
            self._freeze()
        return out

    def _from_store(self, key, args, kwargs) -> Optional[Dict[str, torch.Tensor]]:
        """The first call of `key` through the store: its saved step where one loads and its guards
        pass, else compiled by aot_compile and saved; None where neither works (dynamo's path then)."""
        folder = self.store.path(self.eager, key, args, kwargs, self._options)
        if folder is None or self.store.unloadable(folder):
            return None
        owner = self.eager.__self__
        fn = self.store.load(folder)
        if fn is not None and _guards_pass(fn, owner, args, kwargs):
            self.store.loads += 1
        else:
            try:
                fn = self.store.compile(self.eager, args, kwargs, self._options, folder)
            except Exception as err:  # aot_compile cannot take this step: compile it as before
                self._log(f"compile: the step could not be precompiled ({type(err).__name__}: {_first_line(err)}); "
                          "compiling it in this run only")
                self.store = None
                return None
        self._precompiled[key] = _capturing(fn)
        return self._precompiled[key](owner, *args, **kwargs)


def _guards_pass(fn, owner, args, kwargs) -> bool:
    """Whether a loaded step's saved guards hold for this call (False where they cannot be read)."""
    try:
        return bool(fn.guard_check(owner, *args, **kwargs))
    except Exception:
        return False


def _capturing(fn):
    """A precompiled step whose graph leaves (graph, its arguments, its outputs) in GraphCapture.last
    on each call, as GraphCapture's graphs do (DirectCalls records its replay from them); as it is
    where this torch's aot_compile keeps its graph elsewhere (no replay: the step every call)."""
    try:
        scope, name = fn.fn.__globals__, fn._artifacts.backend_id
        graph = scope[name]
    except (AttributeError, KeyError):
        return fn

    def call(*args):
        outs = graph(*args)
        GraphCapture.last = (graph, args, outs)
        return outs

    scope[name] = call
    return fn


def _first_line(err: Exception) -> str:
    """The first line of an error's message ('' where it has none)."""
    text = str(err).strip()
    return text.splitlines()[0] if text else ""


def _compile_failure(err: Exception) -> bool:
    """A failure of the compiler itself (not an error of the step's own checks)."""
    try:
        from torch._dynamo.exc import BackendCompilerFailed, InternalTorchDynamoError
    except Exception:  # pragma: no cover
        return False
    return isinstance(err, (BackendCompilerFailed, InternalTorchDynamoError))


def _warn(msg: str) -> None:
    print(msg, file=sys.stderr)
