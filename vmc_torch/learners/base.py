"""What every learner shares: the plant seen in normalised units, the options every lattice
learner has, the winner search Eq. (6), the weight update Eq. (13), the training loop, and the
reach (the loop and its parts live in reach.py).

Learner state is one dict of tensors with a leading seed axis S (it moves and saves as a whole).
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Callable, Dict, List, Mapping, Optional

import torch

from ..criteria import Criterion
from ..errors import CheckpointError, ConfigError, DataError, check_last_dim
from ..lattice import Lattice, Schedules
from ..linalg import mat_vec


class UnitPlant:
    """The plant in the learners' units: theta in [-1, 1] at the joint limits, u in [-1, 1] inside
    the images (paper §5.1). `limiter=True` clamps every command to the limits (a hard limiter)."""

    def __init__(self, plant, limiter: bool = True, generator: Optional[torch.Generator] = None, normaliser=None):
        self.plant = plant
        # the network's units: the plant's own, or (deployed on another plant) those it was trained in
        self.norm = plant.normaliser if normaliser is None else normaliser
        self.limiter = limiter
        # sensor-noise stream, if the plant has noise: one stream for the whole batch of seeds
        # (a per-seed stream would need a loop over seeds inside the step), so with noise on,
        # S batched networks see different noise draws than S separate runs would
        self.generator = generator

    def without_stream(self) -> "UnitPlant":
        """This plant without its noise stream (for a compiled step, which draws no noise: a
        torch.Generator among its arguments' attributes makes its saved guards unloadable)."""
        return UnitPlant(self.plant, self.limiter, None, self.norm)

    @property
    def draws_noise(self) -> bool:
        """Whether a look draws from `generator` (the plant has sensor noise): the order of the
        looks then decides which noise each one sees."""
        return self.generator is not None and getattr(getattr(self.plant, "noise", None), "std_px", 0) > 0

    def command(self, theta_unit: torch.Tensor):
        """-> (the command actually sent [..., 6], whether it left the limits [...] bool)."""
        outside = (theta_unit.abs() > 1).any(dim=-1)
        if self.limiter:
            theta_unit = theta_unit.clamp(-1.0, 1.0)
        return theta_unit, outside

    def observe(self, theta_unit: torch.Tensor):
        """Move the arm to theta_unit [..., 6] (already commanded) and look: -> (u_unit [..., 4], x [..., 3] m)."""
        theta = self.norm.theta_from_unit(theta_unit)
        x = self.plant.position(theta)
        u = self.plant.add_noise(self.plant.project(x), self.generator)
        return self.norm.u_to_unit(u), x


@dataclass
class ReachResult:
    """One reach per target: coarse move then k fine moves (Eqs. 27-28 / 7-8).

    theta [k+1, ..., 6] commanded joint vectors (unit); v [k+1, ..., 4] seen positions (unit);
    x [k+1, ..., 3] m reached positions; outside [k+1, ...] bool: the network's output left the
    limits (the limiter acted, or would have); robot_moves [...]: robot moves made.
    """

    theta: torch.Tensor
    v: torch.Tensor
    x: torch.Tensor
    outside: torch.Tensor
    robot_moves: Optional[torch.Tensor] = None  # [...] robot moves made (coarse, fine and backtracks)


PAIRS = ("eta_w", "eta_t", "eta_a", "sigma")  # the Eq. (16) schedules every lattice learner has
TEST_TIME = {"test_time": True}  # field metadata: an option that may change on a trained network


@dataclass
class SOMOptions:
    """What every lattice learner is configured with (`model.<field>`); a learner's own `Options`
    subclasses this, adds its fields and may change the defaults.  Table III gives one value per
    rate: read as the final value of its Eq. (16) schedule, [init, final]."""

    lattice: List[int] = field(default_factory=lambda: [7, 7, 7])  # sides of the 3-D lattice
    schedule: str = "exponential"  # Eq. (16); see vmc_torch.lattice.SCHEDULES
    eta_w: List[float] = field(default_factory=lambda: [1.0, 0.1])  # Eq. (13)
    eta_t: List[float] = field(default_factory=lambda: [0.5, 0.5])  # Eq. (14) / (22)
    eta_a: List[float] = field(default_factory=lambda: [0.9, 0.9])  # Eq. (15) / (26)
    sigma: List[float] = field(default_factory=lambda: [3.0, 1.5])  # lattice spread, Eqs. (7), (13)
    limiter: bool = True  # hard limiter on every commanded joint vector
    a_init_scale: float = 0.1  # initial A ~ U(-a, a), normalised units

    def check(self) -> None:
        """Range checks the types cannot express: one ConfigError line naming the value."""
        from ..lattice import get_schedule

        sides = list(self.lattice)
        if len(sides) != 3 or any(int(s) != s or s < 2 for s in sides):
            raise ConfigError(f"model.lattice must be 3 sides each >= 2, got {sides}")
        get_schedule(self.schedule)
        for name in PAIRS:
            pair = list(getattr(self, name))
            if len(pair) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in pair):
                raise ConfigError(f"model.{name} must be [init, final] with both finite and > 0, got {pair}")
        if not (math.isfinite(self.a_init_scale) and self.a_init_scale >= 0):
            raise ConfigError(f"model.a_init_scale must be a finite value >= 0, got {self.a_init_scale}")


def make_options(options_cls, values: Mapping, model: str):
    """options_cls(**values), refusing a key it does not declare and checking ranges once."""
    known = [f.name for f in fields(options_cls)]
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(f"model.{unknown[0]} is not an option of model={model}. Available: {', '.join(known)}")
    opts = options_cls(**values)
    opts.check()
    return opts


class Learner:
    """Base of KSOM and SubclusterSOM.  Subclasses define `Options`, `init_state`, `step`, `query`.

    Learner(n_seeds, n_train, n_joints=6, device, dtype, **options): the options are `Options`
    fields (checked once, then read-only attributes of the learner); the lattice and the Eq. (16)
    schedules over n_train steps are built from them."""

    name = "base"
    Options = SOMOptions
    # options measured and not kept (results/history.md): name -> the value whose behaviour stayed.
    # A checkpoint that stored one loads when it holds that value (None: any) and is refused otherwise.
    REMOVED_OPTIONS: Dict[str, object] = {}
    model_based = False  # True: plans with the plant's model (set_model), trains on no data

    def __init__(self, n_seeds: int, n_train: int, n_joints: int = 6, device="cpu", dtype=torch.float32,
                 **options):
        if n_seeds < 1:
            raise ConfigError(f"n_seeds must be >= 1, got {n_seeds}")
        self.options = make_options(self.Options, options, self.name)
        for f in fields(self.options):  # read as self.K, self.min_moves, ...
            setattr(self, f.name, getattr(self.options, f.name))
        if isinstance(self.options, SOMOptions):  # a lattice learner (not the model-based reference)
            self.lattice = Lattice(list(self.options.lattice), device=device, dtype=dtype)
            self.schedules = Schedules({k: list(getattr(self.options, k)) for k in PAIRS}, n_train, self.options.schedule)
        self.n_seeds = n_seeds
        self.n_train = n_train
        self.n_joints = n_joints
        self.device = torch.device(device)
        self.dtype = dtype
        self.state: Dict[str, torch.Tensor] = {}
        self.seeds = torch.arange(n_seeds, device=self.device)  # [S] for gathering per seed

    def replicate(self, n: int) -> "Learner":
        """A learner of n x n_seeds networks: this one's state repeated n times along the seed axis
        (block-major: network b = c n_seeds + s is a copy of network s), the same options."""
        return self._copy(self.n_seeds * n, {k: v.repeat(n, *([1] * (v.dim() - 1))) for k, v in self.state.items()})

    @classmethod
    def test_time_options(cls) -> List[str]:
        """The options that may change on a trained network (evaluate's reach.<option>)."""
        return [f.name for f in fields(cls.Options) if f.metadata.get("test_time")]

    def select_seeds(self, index) -> "Learner":
        """A learner of the networks `index` (positions on the seed axis), copied, same options."""
        index = list(index)
        return self._copy(len(index), {k: v[index] for k, v in self.state.items()})

    def with_options(self, **changes) -> "Learner":
        """A learner with a copy of this one's state and some options changed."""
        return self._copy(self.n_seeds, self.state, **changes)

    def _copy(self, n_seeds: int, state: Dict[str, torch.Tensor], **changes) -> "Learner":
        """A learner of this kind with n_seeds networks loaded from `state` (copied), this one's
        options with `changes`, and (model-based) the same model."""
        other = type(self)(n_seeds, self.n_train, self.n_joints, self.device, self.dtype,
                           **{**asdict(self.options), **changes})
        other.load_state_dict(state)
        if self.model_based:
            other.set_model(self.model)
        return other

    # ------------------------------------------------------------------ state
    def state_dict(self) -> Dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.state.items()}  # a snapshot: steps may update in place

    def load_state_dict(self, state: Dict[str, torch.Tensor], copy: bool = True) -> None:
        """Take `state`'s tensors (checked against state_shapes) as this learner's state: copies,
        since steps update in place; copy=False: the tensors themselves where device and dtype
        already match, for a caller whose learner never steps or who hands them over (join_seeds)."""
        expected = self.state_shapes()
        for key, shape in expected.items():
            if key not in state:
                raise CheckpointError(f"checkpoint lacks tensor {key!r} of a {self.name} learner")
            got = tuple(state[key].shape)
            if len(got) != len(shape) or any(e is not None and e != g for e, g in zip(shape, got)):
                raise CheckpointError(f"checkpoint tensor {key!r} has shape {list(got)}, expected "
                                      f"{[e if e is not None else '*' for e in shape]} for this {self.name} learner")
        self.state = {k: state[k].to(device=self.device, dtype=self.dtype if state[k].is_floating_point() else None,
                                     copy=copy) for k in expected}

    def state_shapes(self) -> Dict[str, tuple]:
        raise NotImplementedError

    # ------------------------------------------------------------------ shared pieces of the rules
    def winner(self, u: torch.Tensor) -> torch.Tensor:
        """Eq. (6): mu = argmin_gamma ||u_t - w_gamma||.  u [S, T, 4] -> mu [S, T]."""
        w = self.state["w"]  # [S, L, 4]
        if u.shape[1] == 1:  # a training step: ||w - u||^2 [S, 1, L], one fused kernel when compiled
            # (baddbmm there is an extern call that took ~0.5 ms of a ~1.8 ms compiled sc step)
            return (w - u).square().sum(-1).argmin(dim=-1).unsqueeze(1)
        # ||w||^2 - 2 u.w  [S, T, L] (||u||^2 is the same for every gamma), fused in one op
        d2 = torch.baddbmm(w.square().sum(-1).unsqueeze(1), u, w.transpose(1, 2), alpha=-2)
        return d2.argmin(dim=-1)

    def update_weights(self, u: torch.Tensor, h: torch.Tensor, eta_w) -> None:
        """Eq. (13): w_gamma <- w_gamma + eta_w h_gamma (u_t - w_gamma).  u [S, 4], h [S, L]."""
        w = self.state["w"]
        self.state["w"] = torch.lerp(w, u.unsqueeze(1).expand_as(w), eta_w * h.unsqueeze(-1))

    def gather_neuron(self, key: str, mu: torch.Tensor) -> torch.Tensor:
        """state[key][s, mu[s, ...]]: mu [S, ...] -> [S, ..., *rest].  Eagerly an index_select of
        whole neurons' rows from the [S * L, *rest] view (a row copy each: 2x the advanced index's
        speed on a query's [S, T, C, 6, 14] models; the same values)."""
        x, idx = self.state[key], self.seeds.view(-1, *([1] * (mu.dim() - 1)))
        if torch.compiler.is_compiling() or not x.is_contiguous():
            return x[idx, mu]
        rows = (mu + x.shape[1] * idx).reshape(-1)
        return x.view(-1, *x.shape[2:]).index_select(0, rows).view(*mu.shape, *x.shape[2:])

    # ------------------------------------------------------------------ training
    def prepare_chunk(self, t: int, remaining: int) -> int:
        """How many steps from step t can run before the next host-side check (bank capacity,
        neighbourhood window).  Default: all."""
        return remaining

    def looks_ahead(self) -> bool:
        """Whether `step` takes the next sample (u_next [S, 4]) and returns what the next step
        needs ("next_needs"), which `run_step` hands to `next_window` between the steps.  Default: no."""
        return False

    def before_step(self) -> None:
        """Host side, just before a step: size it (sc: its slot window, from next_window).  Default: nothing."""

    def next_window(self, needs: torch.Tensor) -> None:
        """Host side, after a step: what the next step needs, from this step's "next_needs"."""

    def end_lookahead(self) -> None:
        """Forget what the last step looked ahead to (the next step is not the sample it saw)."""

    def state_changed(self) -> None:
        """Host side, after steps changed the state: drop what was cached from it (a step itself
        changes nothing but the state, so its compiled graph can be called without dynamo).
        Default: nothing."""

    def run_step(self, step: Callable, t, u_t, theta_t, plant: UnitPlant, u_next: Optional[torch.Tensor],
                 **streams) -> Dict[str, torch.Tensor]:
        """One step (or a block of `steps`) as `fit` runs it (step: self.step, self.steps or a
        compiled form), with the host-side work around it; u_next [S, 4]: the next sample, read
        where the learner looks ahead (the last step: any other tensor)."""
        self.before_step()
        if not self.looks_ahead():
            out = step(t, u_t, theta_t, plant, **streams)
        else:
            out = dict(step(t, u_t, theta_t, plant, u_next=u_next, **streams))
            self.next_window(out.pop("next_needs"))
        self.state_changed()
        return out

    def steps(self, t, u, theta, plant: UnitPlant, **streams) -> Dict[str, torch.Tensor]:
        """k consecutive steps in one call (compiled: one graph, so the per-call cost of entering
        compiled code is paid once for k steps): t [k], u [S, k, 4], theta [S, k, n], streams
        [S, k, ...] -> each of `step`'s outputs stacked, [k, S, ...].  Not for a learner that
        looks ahead (its host side sizes every step)."""
        outs = [self.step(t[i], u[:, i], theta[:, i], plant, **{k: v[:, i] for k, v in streams.items()})
                for i in range(t.shape[0])]  # the k steps of one graph, not a batch axis
        return {k: torch.stack([o[k] for o in outs]) for k in outs[0]}

    def block_size(self, steps_per_call: int, compiled: bool) -> int:
        """Steps `fit` runs per call: steps_per_call where the step runs compiled and the learner
        does not look ahead, else 1."""
        return steps_per_call if compiled and not self.looks_ahead() else 1

    @torch.no_grad()
    def fit(self, u_train: torch.Tensor, theta_train: torch.Tensor, plant: UnitPlant,
            x_train: Optional[torch.Tensor] = None,
            on_log: Optional[Callable[[int, Dict[str, torch.Tensor]], None]] = None, log_every: int = 1000,
            progress=None, t_offset: int = 0, streams: Optional[Dict[str, torch.Tensor]] = None,
            compile: bool = False, sync_check: bool = False, steps_per_call: int = 1,
            stop: Optional[Callable[[int], bool]] = None) -> None:
        """Train on the data streams u_train [S, N, 4], theta_train [S, N, 6] (unit), one sample per
        seed per step.  on_log(t, means) gets per-seed running means [S] every log_every steps:
        err_px (the step's fine move vs its target) and, given x_train [S, N, 3] m, err_mm.
        streams: the learner's random streams [S, N, ...] (see draw_streams).  compile: run the
        step compiled by torch.compile(fullgraph=True), one graph per shape_key
        (see vmc_torch.learners.compiled); the seconds spent compiling are `self.compile_seconds`.
        steps_per_call: compiled, and where the learner does not look ahead, this many steps per
        call of one graph (`steps`; each chunk of prepare_chunk is cut to a multiple of it, and
        the steps left at the end of training run eagerly).
        sync_check (CUDA): every step runs under torch.cuda.set_sync_debug_mode("error").
        stop(t): asked after each step (block) with the steps done, t_offset included; True ends
        fit there (a checkpoint, an interrupt: vmc_torch.resume).  After fit, `steps_done` is the
        steps this call ran and `robot_moves` [S] their robot moves (summed); log points stay at
        multiples of log_every from step 0 whatever t_offset is."""
        from .compiled import StepRunner, check_steps_per_call

        streams = streams or {}
        check_last_dim(u_train, 4, "u_train")
        check_last_dim(theta_train, self.n_joints, "theta_train")
        S, N = u_train.shape[:2]
        if S != self.n_seeds:
            raise DataError(f"u_train has {S} seeds, the learner has {self.n_seeds}")
        u_half = plant.norm.u_half.to(u_train)
        robot_moves = torch.zeros(S, device=self.device, dtype=self.dtype)
        step = StepRunner(self.step, self.shape_key, compile and self.compilable(plant), self.device,
                          sync_check=sync_check)
        if step.compiled:  # (compilable: no noise to draw, so the same numbers)
            plant = plant.without_stream()
        block = self.block_size(check_steps_per_call(steps_per_call), step.compiled)
        if block > 1:  # the k-step graph instead of the one-step one (which then runs only eagerly)
            step = StepRunner(self.steps, self.shape_key, True, self.device, sync_check=sync_check)
            block = block if step.compiled else 1
        ts = torch.arange(t_offset, t_offset + N, device=self.device, dtype=torch.float64).to(self.dtype)  # [N]
        # one step's inputs as views made at once (unbind), its outputs kept and reduced every
        # log_every steps: the loop adds no eager op per step (logging cost ~0.03 ms a step, sc, 1 seed)
        t_steps, u_steps, theta_steps = ts.unbind(0), u_train.unbind(1), theta_train.unbind(1)
        stream_steps = {k: v.unbind(1) for k, v in streams.items()}
        outputs: List[Dict[str, torch.Tensor]] = []  # a step's [S, ...] or a block's [k, S, ...]
        t, next_check, next_log = 0, 0, min(log_every - t_offset % log_every, N)
        self.end_lookahead()  # the first step: the chunk's window (no step has looked ahead for it)
        while t < N:
            if t == next_check:
                n = max(1, self.prepare_chunk(t + t_offset, N - t))
                next_check = t + (n - n % block if n >= block else n)
            if block > 1 and t + block <= min(next_check, next_log):  # (a block never looks ahead)
                outputs.append(self.run_step(step, ts[t:t + block], u_train[:, t:t + block],
                                             theta_train[:, t:t + block], plant, None,
                                             **{name: v[:, t:t + block] for name, v in streams.items()}))
                n = block
            else:
                # (the last step looks ahead to another view of its own sample: one tensor given
                # twice would be a graph of its own)
                u_next = u_steps[t + 1] if t + 1 < N else u_train.select(1, t)
                out = self.run_step(step if block == 1 else self.step, t_steps[t], u_steps[t], theta_steps[t],
                                    plant, u_next, **{name: v[t] for name, v in stream_steps.items()})
                outputs.append({name: v.unsqueeze(0) for name, v in out.items()} if block > 1 else out)
                n = 1
            t += n
            if progress is not None:
                progress.update(n)
            if t == next_log:
                next_log = min(t + log_every, N)
                join = torch.cat if block > 1 else torch.stack
                stats = {name: join([o[name] for o in outputs]) for name in outputs[0]}  # [n, S, ...]
                window = slice(t - stats["v1"].shape[0], t)
                outputs = []
                if "robot_moves" in stats:
                    robot_moves = robot_moves + stats["robot_moves"].sum(0)
                if on_log is not None:
                    means = {"err_px": ((stats.pop("v1") - u_train[:, window].transpose(0, 1)) * u_half).norm(dim=-1).mean(0)}
                    x1 = stats.pop("x1")
                    if x_train is not None:
                        means["err_mm"] = 1000 * (x1 - x_train[:, window].transpose(0, 1)).norm(dim=-1).mean(0)
                    means.update({k: v.mean(0) for k, v in stats.items()})
                    on_log(t + t_offset, means)
            if stop is not None and stop(t + t_offset):
                break
        self.end_lookahead()  # a step after fit is not the one the last step looked ahead to
        if outputs and "robot_moves" in outputs[0]:  # stopped between log points: the steps since the last
            robot_moves = robot_moves + torch.cat([o["robot_moves"].view(-1, S) for o in outputs]).sum(0)
        self.steps_done, self.robot_moves = t, robot_moves
        self.robot_moves_per_sample = robot_moves / max(N, 1)  # [S] robot moves per training sample
        self.compile_seconds = step.compile_seconds
        self.compiles = step.compiles  # the shape keys that compiled (one graph each)
        self.compiled = step.compiled

    def compact(self) -> None:
        """Drop state that training kept as headroom and solving does not need (after training or
        loading).  Default: nothing."""

    def shape_key(self):
        """What a compiled step's graph depends on, besides its inputs: the state's shapes (and a
        learner's windows).  A new key is a (timed) recompile."""
        return tuple((k, v.shape) for k, v in self.state.items())

    def compilable(self, plant: UnitPlant) -> bool:
        """Whether the step can run compiled with this plant: sensor noise draws from a
        torch.Generator, which torch.compile cannot trace, so a noisy plant trains eagerly."""
        noise = getattr(plant.plant, "noise", None)
        if noise is not None and getattr(noise, "std_px", 0) > 0:
            import sys

            print("compile=true: the plant has sensor noise (a torch.Generator draw torch.compile cannot "
                  "trace); training runs the eager step", file=sys.stderr)
            return False
        return True

    @torch.no_grad()
    def train_step(self, t, u_t, theta_t, plant: UnitPlant, **streams) -> Dict[str, torch.Tensor]:
        """One training step on its own: the host-side checks `fit` makes once per chunk, then `step`."""
        self.prepare_chunk(int(t), 1)
        self.before_step()
        out = self.step(torch.as_tensor(t, device=self.device, dtype=self.dtype), u_t, theta_t, plant, **streams)
        self.state_changed()
        return out

    def draw_streams(self, n: int, generator: torch.Generator) -> Dict[str, torch.Tensor]:
        """Per-seed random streams a learner's steps consume ([n, ...] each), drawn with the seed's
        data generator before training so batched seeds equal separate runs.  Default: none."""
        return {}

    def step(self, t, u_t, theta_t, plant: UnitPlant, **streams) -> Dict[str, torch.Tensor]:
        """The tensor program of one step (no host sync; shapes fixed between capacity checks)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ solving
    def query(self, u: torch.Tensor, criterion: Criterion, theta_current: Optional[torch.Tensor]):
        """u [S, T, 4] unit -> (theta0 [S, T, 6] coarse output, A [S, T, 6, 4] for the fine moves)."""
        raise NotImplementedError

    def shared_query(self, u: torch.Tensor, theta_current: Optional[torch.Tensor] = None):
        """A context in which the reaches to exactly these targets u [S, T, 4] and theta_current (the
        same tensor objects, e.g. one chunk reached with each criterion in turn) may reuse what their
        queries share: everything but the criterion's choice.  Default: nothing is shared."""
        return contextlib.nullcontext()

    def reach_parts(self, own_query: bool = True) -> List:
        """The refinements (vmc_torch.learners.reach parts) this learner plugs into its reach;
        `own_query` is False when the caller supplies the coarse output (e.g. Eqs. 32-33).  None."""
        return []

    def reach(self, u: torch.Tensor, plant: UnitPlant, criterion: Criterion = "la",
              theta_current: Optional[torch.Tensor] = None, fine_steps: int = 1,
              query: Optional[Callable] = None) -> ReachResult:
        """The coarse move Eq. (27) then fine moves Eq. (28) (KSOM: Eqs. 7-8), through the plant,
        with this learner's reach parts.  u [S, T, 4] unit targets; theta_current [S, T, 6] unit
        (lazy arm). `query(u, criterion, theta_current) -> (theta0, A)` replaces `self.query`."""
        from .reach import reach

        return reach(query or self.query, u, plant, criterion, theta_current, fine_steps,
                     self.reach_parts(own_query=query is None), learner=self)


EPS_DV2 = 1e-12  # Eqs. (12), (26) guard: no Jacobian step from a move that was not seen to move


class Explores:
    """A learner whose training fine moves add a Gaussian joint perturbation of std `explore`
    (an option, normalised joint units; 0: none), drawn per seed before training so that batched
    seeds equal separate runs.  It excites the image directions (and the arm's self-motion) the
    secant update of A would otherwise never see; test-time reaches add nothing."""

    explore: float

    def draw_streams(self, n: int, generator: torch.Generator) -> Dict[str, torch.Tensor]:
        """{"explore": [n, 6]}: the perturbation of each training step's fine move (normalised)."""
        return {"explore": self.explore * torch.randn((n, self.n_joints), generator=generator,
                                                      device=self.device, dtype=self.dtype)}


def check_explore(explore: float) -> None:
    if not (math.isfinite(explore) and explore >= 0):
        raise ConfigError(f"model.explore must be a finite value >= 0 (normalised joint std), got {explore}")


def secant_gain(dv: torch.Tensor) -> torch.Tensor:
    """1 / ||dv||^2, and 0 where ||dv||^2 <= EPS_DV2 (the normalised step of Eqs. (12), (26)): [...]."""
    dv2 = dv.square().sum(-1)
    return torch.where(dv2 > EPS_DV2, 1.0 / dv2.clamp_min(EPS_DV2), torch.zeros_like(dv2))


def broyden_update(A: torch.Tensor, dtheta: torch.Tensor, dv: torch.Tensor, rate=1.0) -> torch.Tensor:
    """The rank-one secant step of Eq. (26): A + rate (dtheta - A dv) dv^T / ||dv||^2 (Broyden's
    update at rate 1), skipped where ||dv||^2 is tiny.  A [..., 6, 4]; rate a float or [...]."""
    err = (rate * secant_gain(dv)).unsqueeze(-1) * (dtheta - mat_vec(A, dv))
    return torch.addcmul(A, err.unsqueeze(-1), dv.unsqueeze(-2))


def uniform(shape, generator: torch.Generator, low: float, high: float, device, dtype) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=generator, device=device, dtype=dtype)


def per_seed(draw: Callable[[torch.Generator], torch.Tensor], generators: List[torch.Generator]) -> torch.Tensor:
    """Stack one draw per seed, each from its own generator: [S, ...] (initialisation only)."""
    return torch.stack([draw(g) for g in generators])
