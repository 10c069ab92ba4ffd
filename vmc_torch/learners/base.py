"""What the two learners share: the plant seen in normalised units, the lattice and schedules,
the winner search Eq. (6), the weight update Eq. (13), the training loop and the reach loop.

Learner state is one dict of tensors with a leading seed axis S (it moves and saves as a whole).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

import torch

from ..criteria import Criterion
from ..errors import CheckpointError, ConfigError, DataError, check_last_dim
from ..lattice import Lattice, Schedules


class UnitPlant:
    """The plant in the learners' units: theta in [-1, 1] at the joint limits, u in [-1, 1] inside
    the images (paper §5.1). `limiter=True` clamps every command to the limits (a hard limiter)."""

    def __init__(self, plant, limiter: bool = True, generator: Optional[torch.Generator] = None):
        self.plant = plant
        self.norm = plant.normaliser
        self.limiter = limiter
        # sensor-noise stream, if the plant has noise: one stream for the whole batch of seeds
        # (a per-seed stream would need a loop over seeds inside the step), so with noise on,
        # S batched networks see different noise draws than S separate runs would
        self.generator = generator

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
    limits (the limiter acted, or would have); moves [...]: robot moves made.
    """

    theta: torch.Tensor
    v: torch.Tensor
    x: torch.Tensor
    outside: torch.Tensor
    moves: Optional[torch.Tensor] = None  # [...] robot moves made (coarse, fine and backtracks)


class Learner:
    """Base of KSOM and SubclusterSOM.  Subclasses define `init_state`, `step`, `query`."""

    name = "base"
    limit_aware = False  # scale fine steps to stay inside the limits (sc)
    backtracks = 0  # halvings of a fine step that made the image error worse (sc)
    broyden = False  # update the reach's own copy of A from each fine move it makes (sc)
    restarts = 0  # moves to the criterion's next candidate when a reach stalls (sc; needs `ranked`)
    probe = 0  # times a stalled reach may measure the image Jacobian by joint probes (sc)
    probe_step = 0.01  # the probes' joint step (normalised)
    stall_ratio, stall_px = 0.5, 0.3  # stalled: a fine step kept > stall_ratio of an error > stall_px

    def __init__(self, lattice: Lattice, n_seeds: int, schedules: Schedules, n_joints: int = 6,
                 device="cpu", dtype=torch.float32):
        if n_seeds < 1:
            raise ConfigError(f"n_seeds must be >= 1, got {n_seeds}")
        self.lattice = lattice.to(device=device, dtype=dtype)
        self.n_seeds = n_seeds
        self.n_joints = n_joints
        self.schedules = schedules
        self.device = torch.device(device)
        self.dtype = dtype
        self.state: Dict[str, torch.Tensor] = {}
        self.seeds = torch.arange(n_seeds, device=self.device)  # [S] for gathering per seed

    # ------------------------------------------------------------------ state
    def state_dict(self) -> Dict[str, torch.Tensor]:
        return {k: v.clone() for k, v in self.state.items()}  # a snapshot: steps may update in place

    def load_state_dict(self, state: Dict[str, torch.Tensor]) -> None:
        expected = self.state_shapes()
        for key, shape in expected.items():
            if key not in state:
                raise CheckpointError(f"checkpoint lacks tensor {key!r} of a {self.name} learner")
            got = tuple(state[key].shape)
            if len(got) != len(shape) or any(e is not None and e != g for e, g in zip(shape, got)):
                raise CheckpointError(f"checkpoint tensor {key!r} has shape {list(got)}, expected "
                                      f"{[e if e is not None else '*' for e in shape]} for this {self.name} learner")
        self.state = {k: state[k].to(device=self.device, dtype=self.dtype if state[k].is_floating_point() else None,
                                     copy=True) for k in expected}  # own copies: steps may update in place

    def state_shapes(self) -> Dict[str, tuple]:
        raise NotImplementedError

    # ------------------------------------------------------------------ shared pieces of the rules
    def winner(self, u: torch.Tensor) -> torch.Tensor:
        """Eq. (6): mu = argmin_gamma ||u_t - w_gamma||.  u [S, T, 4] -> mu [S, T]."""
        w = self.state["w"]  # [S, L, 4]
        # ||w||^2 - 2 u.w  [S, T, L] (||u||^2 is the same for every gamma), fused in one op
        d2 = torch.baddbmm(w.square().sum(-1).unsqueeze(1), u, w.transpose(1, 2), alpha=-2)
        return d2.argmin(dim=-1)

    def update_weights(self, u: torch.Tensor, h: torch.Tensor, eta_w) -> None:
        """Eq. (13): w_gamma <- w_gamma + eta_w h_gamma (u_t - w_gamma).  u [S, 4], h [S, L]."""
        w = self.state["w"]
        self.state["w"] = torch.lerp(w, u.unsqueeze(1).expand_as(w), eta_w * h.unsqueeze(-1))

    def gather_neuron(self, key: str, mu: torch.Tensor) -> torch.Tensor:
        """state[key][s, mu[s, ...]]: mu [S, ...] -> [S, ..., *rest]."""
        idx = self.seeds.view(-1, *([1] * (mu.dim() - 1)))
        return self.state[key][idx, mu]

    # ------------------------------------------------------------------ training
    def steps_until_check(self, t: int, remaining: int) -> int:
        """How many steps from step t can run before the next host-side check (bank capacity,
        neighbourhood window).  Default: all."""
        return remaining

    @torch.no_grad()
    def fit(self, u_train: torch.Tensor, theta_train: torch.Tensor, plant: UnitPlant,
            x_train: Optional[torch.Tensor] = None,
            on_log: Optional[Callable[[int, Dict[str, torch.Tensor]], None]] = None, log_every: int = 1000,
            progress=None, t_offset: int = 0, streams: Optional[Dict[str, torch.Tensor]] = None) -> None:
        """Train on the data streams u_train [S, N, 4], theta_train [S, N, 6] (unit), one sample per
        seed per step.  on_log(t, means) gets per-seed running means [S] every log_every steps:
        err_px (the step's fine move vs its target) and, given x_train [S, N, 3] m, err_mm.
        streams: the learner's random streams [S, N, ...] (see draw_streams)."""
        streams = streams or {}
        check_last_dim(u_train, 4, "u_train")
        check_last_dim(theta_train, self.n_joints, "theta_train")
        S, N = u_train.shape[:2]
        if S != self.n_seeds:
            raise DataError(f"u_train has {S} seeds, the learner has {self.n_seeds}")
        u_half = plant.norm.u_half.to(u_train)
        running: Dict[str, torch.Tensor] = {}
        moves = torch.zeros(S, device=self.device, dtype=self.dtype)
        t, next_check = 0, 0
        while t < N:
            if t == next_check:
                next_check = t + max(1, self.steps_until_check(t + t_offset, N - t))
            u_t = u_train[:, t]
            stats = self.step(torch.tensor(float(t + t_offset), device=self.device, dtype=self.dtype),
                             u_t, theta_train[:, t], plant, **{k: v[:, t] for k, v in streams.items()})
            if "moves" in stats:
                moves = moves + stats["moves"]
            if on_log is not None:
                logged = {"err_px": ((stats.pop("v1") - u_t) * u_half).norm(dim=-1)}
                x1 = stats.pop("x1")
                if x_train is not None:
                    logged["err_mm"] = 1000 * (x1 - x_train[:, t]).norm(dim=-1)
                logged.update(stats)
                for k, v in logged.items():
                    running[k] = running.get(k, 0) + v
            t += 1
            if progress is not None:
                progress.update(1)
            if on_log is not None and (t % log_every == 0 or t == N):
                n = log_every if t % log_every == 0 else t % log_every
                on_log(t + t_offset, {k: v / n for k, v in running.items()})
                running = {}
        self.moves_per_sample = moves / max(N, 1)  # [S] robot moves per training sample

    @torch.no_grad()
    def train_step(self, t, u_t, theta_t, plant: UnitPlant, **streams) -> Dict[str, torch.Tensor]:
        """One training step on its own: the host-side checks `fit` makes once per chunk, then `step`."""
        self.steps_until_check(int(t), 1)
        return self.step(torch.as_tensor(t, device=self.device, dtype=self.dtype), u_t, theta_t, plant, **streams)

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

    @torch.no_grad()
    def reach(self, u: torch.Tensor, plant: UnitPlant, criterion: Criterion = "la",
              theta_current: Optional[torch.Tensor] = None, fine_steps: int = 1,
              query: Optional[Callable] = None) -> ReachResult:
        """The coarse move Eq. (27) then fine moves Eq. (28) (KSOM: Eqs. 7-8), through the plant.

        u [S, T, 4] unit targets; theta_current [S, T, 6] unit (lazy arm).  Commands pass the
        plant's limiter; `outside` records where the network asked for more than the limits.
        `query(u, criterion, theta_current) -> (theta0, A)` replaces `self.query` (e.g. Eqs. 32-33).
        A reach is stalled when a fine step kept more than `stall_ratio` of an image error above
        `stall_px`; with `probe` it then measures J by joint probes and goes on with its
        pseudo-inverse, with `restarts` (own query only) it moves to the criterion's next candidate.
        """
        if fine_steps < 0:
            raise ConfigError(f"fine_steps must be >= 0, got {fine_steps}")
        restarts = self.restarts if query is None else 0
        watch = bool(restarts or self.probe)  # look for stalled reaches
        if restarts:  # the criterion's next candidates, for reaches that stall (sc)
            alt_theta0, alt_A, alt_valid = self.ranked(u, criterion, theta_current, restarts + 1)
            theta0, A = alt_theta0[0], alt_A[0]
            used = torch.zeros(u.shape[:-1], device=u.device, dtype=torch.long)  # [S, T] candidates left behind
        else:
            theta0, A = (query or self.query)(u, criterion, theta_current)
        if watch:
            stalled = torch.zeros(u.shape[:-1], device=u.device, dtype=torch.bool)
            probed = torch.zeros(u.shape[:-1], device=u.device, dtype=torch.long)  # [S, T] probes made
            u_half = plant.norm.u_half.to(u)
        thetas, vs, xs, outs = [], [], [], []
        theta, outside = plant.command(theta0)
        v, x = plant.observe(theta)
        moves = torch.ones(theta.shape[:-1], device=theta.device, dtype=theta.dtype)
        for k in range(fine_steps + 1):
            if k > 0:
                if self.probe and k > 1:  # a stalled reach (none before one fine step) measures the
                    # image Jacobian where it is, keeping its branch (computed for every target,
                    # fixed shapes; the arm moves only where probe_now)
                    probe_now = stalled & (probed < self.probe)
                    J = probe_jacobian(plant, theta, v, self.probe_step)  # [S, T, 4, 6]
                    free = (theta.abs() < 1 - 1e-6).to(J)  # a joint on its limit cannot help
                    A = torch.where(probe_now[..., None, None], position_pinv(J * free.unsqueeze(-2)), A)
                    moves = moves + probe_now * theta.shape[-1]
                    probed, stalled = probed + probe_now, stalled & ~probe_now
                step = (A @ (u - v).unsqueeze(-1)).squeeze(-1)  # Eq. (28)
                if self.limit_aware:
                    step = free_step(theta, step)
                    step = step * step_into_limits(theta, step).unsqueeze(-1)
                restart = torch.zeros_like(outside)
                if restarts:  # a stalled reach moves to the next candidate's coarse output instead
                    nxt = (used + 1).clamp(max=restarts).unsqueeze(0)
                    restart = stalled & (used < restarts) & alt_valid.gather(0, nxt).squeeze(0)
                    pick = restart.unsqueeze(-1)
                    step = torch.where(pick, _take(alt_theta0, nxt) - theta, step)
                    A = torch.where(pick.unsqueeze(-1), _take(alt_A, nxt), A)
                    used = used + restart
                new, outside = plant.command(theta + step)
                v_new, x_new = plant.observe(new)
                tried, v_tried = new, v_new  # the last move tried: what Broyden learns from
                if self.backtracks:
                    # a fine step that made the image error worse is halved (fixed count, masked: a
                    # real arm moves only where `worse`); one still worse after the last halving is
                    # undone (the arm goes back to where it was, one more move). A restart is kept.
                    err = (u - v).norm(dim=-1)
                    for b in range(self.backtracks + 1):
                        worse = ((u - v_new).norm(dim=-1) > err) & ~restart
                        moves = moves + worse
                        pick = worse.unsqueeze(-1)
                        if b == self.backtracks:
                            tried, v_tried = new, v_new
                            new, v_new, x_new = torch.where(pick, theta, new), torch.where(pick, v, v_new), torch.where(pick, x, x_new)
                            outside = outside & ~worse
                            break
                        step = torch.where(pick, step / 2, step)
                        half, half_out = plant.command(theta + step)
                        v_half, x_half = plant.observe(half)
                        new, v_new, x_new = torch.where(pick, half, new), torch.where(pick, v_half, v_new), torch.where(pick, x_half, x_new)
                        outside = torch.where(worse, half_out, outside)
                if self.broyden:  # learn from the move just tried, kept or undone (Broyden's secant update)
                    A = torch.where(restart[..., None, None], A, broyden_update(A, tried - theta, v_tried - v))
                if watch:  # stalled: this fine step kept more than stall_ratio of an error above stall_px
                    err_px, new_px = ((u - v) * u_half).norm(dim=-1), ((u - v_new) * u_half).norm(dim=-1)
                    stalled = ~restart & (new_px > self.stall_ratio * err_px) & (new_px > self.stall_px)
                theta, v, x = new, v_new, x_new
                moves = moves + 1
            thetas.append(theta)
            vs.append(v)
            xs.append(x)
            outs.append(outside)
        return ReachResult(torch.stack(thetas), torch.stack(vs), torch.stack(xs), torch.stack(outs), moves)


def probe_jacobian(plant: UnitPlant, theta: torch.Tensor, v: torch.Tensor, delta: float) -> torch.Tensor:
    """The image Jacobian du/dtheta [..., 4, n] at theta [..., n] (seen at v [..., 4]) by one
    small move of each joint in turn (n robot moves), each towards the inside of its range."""
    n = theta.shape[-1]
    sign = torch.where(theta > 0, -1.0, 1.0).to(theta)
    cols = []
    for i in range(n):
        d = delta * sign[..., i]
        moved = theta.clone()
        moved[..., i] = moved[..., i] + d
        v_i, _ = plant.observe(moved)
        cols.append((v_i - v) / d.unsqueeze(-1))
    return torch.stack(cols, dim=-1)


def position_pinv(J: torch.Tensor, rtol: float = 1e-6) -> torch.Tensor:
    """Pseudo-inverse [..., n, 4] of an image Jacobian J [..., 4, n] truncated to rank 3: the two
    images see one 3-D point, so J's fourth singular value is measurement error (inverting it
    would send the arm far off along a direction the images cannot follow); singular values below
    rtol x the largest (joints masked out) are dropped too."""
    U, sv, Vh = torch.linalg.svd(J, full_matrices=False)
    keep = (torch.arange(sv.shape[-1], device=J.device) < 3) & (sv > rtol * sv[..., :1])
    inv = torch.where(keep, 1.0 / sv.clamp_min(torch.finfo(J.dtype).tiny), torch.zeros_like(sv))
    return Vh.transpose(-1, -2) @ (inv.unsqueeze(-1) * U.transpose(-1, -2))


def _take(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x [n, S, T, ...] at index [1, S, T] along the first axis -> [S, T, ...]."""
    return torch.take_along_dim(x, index.view(*index.shape, *([1] * (x.dim() - 3))), dim=0).squeeze(0)


EPS_DV2 = 1e-12  # Eqs. (12), (26) guard: no Jacobian step from a move that was not seen to move


def secant_gain(dv: torch.Tensor) -> torch.Tensor:
    """1 / ||dv||^2, and 0 where ||dv||^2 <= EPS_DV2 (the normalised step of Eqs. (12), (26)): [...]."""
    dv2 = dv.square().sum(-1)
    return torch.where(dv2 > EPS_DV2, 1.0 / dv2.clamp_min(EPS_DV2), torch.zeros_like(dv2))


def broyden_update(A: torch.Tensor, dtheta: torch.Tensor, dv: torch.Tensor, rate=1.0) -> torch.Tensor:
    """The rank-one secant step of Eq. (26): A + rate (dtheta - A dv) dv^T / ||dv||^2 (Broyden's
    update at rate 1), skipped where ||dv||^2 is tiny.  A [..., 6, 4]; rate a float or [...]."""
    err = (rate * secant_gain(dv)).unsqueeze(-1) * (dtheta - (A @ dv.unsqueeze(-1)).squeeze(-1))
    return torch.addcmul(A, err.unsqueeze(-1), dv.unsqueeze(-2))


def free_step(theta: torch.Tensor, step: torch.Tensor, tol: float = 1e-9) -> torch.Tensor:
    """Drop the components of a step that push a joint already on its limit further out, so one
    blocked joint does not freeze the others (then scale with step_into_limits): [..., 6]."""
    blocked = ((theta >= 1 - tol) & (step > 0)) | ((theta <= -1 + tol) & (step < 0))
    return torch.where(blocked, torch.zeros_like(step), step)


def step_into_limits(theta: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """The largest alpha in [0, 1] with theta + alpha step inside [-1, 1] (theta inside): [...].
    Scaling the whole step keeps its direction, unlike a per-joint clamp."""
    room = torch.where(step > 0, 1 - theta, -1 - theta)  # signed distance to the limit along each joint
    ratio = torch.where(step.abs() > 1e-12, room / step, torch.ones_like(step))
    return ratio.clamp(0.0, 1.0).amin(dim=-1)


def uniform(shape, generator: torch.Generator, low: float, high: float, device, dtype) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=generator, device=device, dtype=dtype)


def per_seed(draw: Callable[[torch.Generator], torch.Tensor], generators: List[torch.Generator]) -> torch.Tensor:
    """Stack one draw per seed, each from its own generator: [S, ...] (initialisation only)."""
    return torch.stack([draw(g) for g in generators])
