"""The reach: a coarse move Eq. (27) then fine moves Eq. (28) (KSOM: Eqs. 7-8), through the plant,
and the parts a learner may plug into it (`Learner.reach_parts`).

The loop itself only moves the arm and looks; each refinement is a `ReachPart` with hooks that
read and change one `ReachState`, called in the order the learner lists its parts:

    begin(r, ...)   once, before the coarse move (may supply the coarse output, e.g. LandingJacobian)
    before_step(r)  at the start of each fine step (LandingJacobian, Probe)
    shape_step(r)   on the proposed step r.step (LimitAware)
    after_move(r)   after the arm moved to r.new and looked (Backtrack)
    learn(r)        from the move just tried (Broyden)
    end_step(r)     before the arm's state advances (StallWatch)

Every part is tensor ops with masks (a real arm moves only where a mask says so): fixed shapes,
no host sync, no loop over seeds or targets.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch

from ..errors import ConfigError
from ..linalg import mat_vec
from .base import ReachResult, UnitPlant, broyden_update

# reaches one fine step may probe (fixed shapes, see Probe): this share of a batch, and at least
# PROBE_MIN (all of a small batch: a trajectory's points, a test)
PROBE_BUDGET, PROBE_MIN = 0.125, 256


@dataclass
class ReachState:
    """What one reach knows at a fine step; every tensor has the targets' leading shape [S, T].

    u [.., 4] target (unit); theta [.., 6], v [.., 4], x [.., 3] m: where the arm is; A [.., 6, 4]
    the map of Eq. (28); outside [..] the last command left the limits; robot_moves [..] robot moves
    so far; k the fine step (1-based); step [.., 6] the proposed joint step; new, v_new, x_new:
    where the move went; tried, v_tried: the last
    move tried (kept or undone: what Broyden learns from); stalled [..] or None (StallWatch)."""

    u: torch.Tensor
    plant: UnitPlant
    theta: torch.Tensor = None
    v: torch.Tensor = None
    x: torch.Tensor = None
    A: torch.Tensor = None
    outside: torch.Tensor = None
    robot_moves: torch.Tensor = None
    k: int = 0
    step: torch.Tensor = None
    new: torch.Tensor = None
    v_new: torch.Tensor = None
    x_new: torch.Tensor = None
    tried: torch.Tensor = None
    v_tried: torch.Tensor = None
    stalled: Optional[torch.Tensor] = None


class ReachPart:
    """A refinement of the reach loop; every hook does nothing unless a part overrides it."""

    def begin(self, r: ReachState, learner, criterion, theta_current):
        """-> (theta0, A) to replace the learner's query, or None."""
        return None

    def before_step(self, r: ReachState) -> None:
        pass

    def shape_step(self, r: ReachState) -> None:
        pass

    def after_move(self, r: ReachState) -> None:
        pass

    def learn(self, r: ReachState) -> None:
        pass

    def end_step(self, r: ReachState) -> None:
        pass


@torch.no_grad()
def reach(query: Callable, u: torch.Tensor, plant: UnitPlant, criterion, theta_current: Optional[torch.Tensor],
          fine_steps: int, parts: Sequence[ReachPart] = (), learner=None) -> ReachResult:
    """The coarse move Eq. (27) then `fine_steps` fine moves Eq. (28) through the plant.

    query(u, criterion, theta_current) -> (theta0 [S, T, 6], A [S, T, 6, 4]); u [S, T, 4] unit
    targets; theta_current [S, T, 6] unit (lazy arm). Commands pass the plant's limiter; `outside`
    records where the output asked for more than the limits."""
    if fine_steps < 0:
        raise ConfigError(f"fine_steps must be >= 0, got {fine_steps}")
    r = ReachState(u=u, plant=plant)
    coarse = None
    for p in parts:
        coarse = p.begin(r, learner, criterion, theta_current) or coarse
    theta0, A = coarse if coarse is not None else query(u, criterion, theta_current)
    r.A = A
    r.theta, r.outside = plant.command(theta0)
    r.v, r.x = plant.observe(r.theta)
    r.robot_moves = torch.ones(r.theta.shape[:-1], device=r.theta.device, dtype=r.theta.dtype)
    thetas, vs, xs, outs = [r.theta], [r.v], [r.x], [r.outside]
    for k in range(1, fine_steps + 1):
        r.k = k
        for p in parts:
            p.before_step(r)
        r.step = mat_vec(r.A, u - r.v)  # Eq. (28)
        for p in parts:
            p.shape_step(r)
        r.new, r.outside = plant.command(r.theta + r.step)
        r.v_new, r.x_new = plant.observe(r.new)
        r.tried, r.v_tried = r.new, r.v_new
        for p in parts:
            p.after_move(r)
        for p in parts:
            p.learn(r)
        for p in parts:
            p.end_step(r)
        r.theta, r.v, r.x = r.new, r.v_new, r.x_new
        r.robot_moves = r.robot_moves + 1
        thetas.append(r.theta)
        vs.append(r.v)
        xs.append(r.x)
        outs.append(r.outside)
    return ReachResult(torch.stack(thetas), torch.stack(vs), torch.stack(xs), torch.stack(outs), r.robot_moves)


# ---------------------------------------------------------------------------------------- parts
class LimitAware(ReachPart):
    """§4.4: drop step components that push a joint already on its limit outward, then scale what
    is left (direction kept) to stay inside the limits."""

    def shape_step(self, r: ReachState) -> None:
        step = free_step(r.theta, r.step)
        r.step = step * step_into_limits(r.theta, step).unsqueeze(-1)


class StallWatch(ReachPart):
    """Marks a reach stalled when its fine step kept more than `ratio` of an image error above
    `px` (pixels); Probe acts on stalled reaches."""

    def __init__(self, ratio: float, px: float):
        self.ratio, self.px = float(ratio), float(px)

    def begin(self, r: ReachState, learner, criterion, theta_current):
        r.stalled = torch.zeros(r.u.shape[:-1], device=r.u.device, dtype=torch.bool)
        self.u_half = r.plant.norm.u_half.to(r.u)

    def end_step(self, r: ReachState) -> None:
        err_px = ((r.u - r.v) * self.u_half).norm(dim=-1)
        new_px = ((r.u - r.v_new) * self.u_half).norm(dim=-1)
        r.stalled = (new_px > self.ratio * err_px) & (new_px > self.px)


class Probe(ReachPart):
    """A stalled reach measures the image Jacobian where the arm is, by one move of `delta` of each
    joint (n robot moves), and goes on with its rank-3 pseudo-inverse over the joints not on a limit,
    keeping its branch; up to `times` per reach, never before the second fine step (none can be
    stalled yet). Fixed shapes: each fine step probes a fixed share `budget` of the batch (at least
    PROBE_MIN reaches), the stalled ones first (in batch order); a stalled reach past the budget
    takes its fine step unprobed (on the default network 7 % of reaches stall at the second fine
    step, < 2 % later)."""

    def __init__(self, times: int, delta: float, budget: float = PROBE_BUDGET):
        self.times, self.delta, self.budget = int(times), float(delta), float(budget)

    def begin(self, r: ReachState, learner, criterion, theta_current):
        self.probed = torch.zeros(r.u.shape[:-1], device=r.u.device, dtype=torch.long)

    def before_step(self, r: ReachState) -> None:
        if r.k < 2:
            return
        want = r.stalled & (self.probed < self.times)
        lead, n = want.shape, r.theta.shape[-1]
        B = want.numel()
        K = min(B, max(PROBE_MIN, math.ceil(self.budget * B)))
        # the first K reaches that want a probe (then any others): a stable sort of ~want, no host sync
        pick = torch.sort((~want).reshape(B).to(torch.uint8), stable=True).indices[:K]  # [K]
        probe_now = torch.zeros(B, device=want.device, dtype=torch.bool).index_copy(
            0, pick, want.reshape(B)[pick]).view(lead)
        theta = r.theta.reshape(B, n)[pick]
        J = probe_jacobian(r.plant, theta, r.v.reshape(B, -1)[pick], self.delta)  # [K, 4, n]
        free = (theta.abs() < 1 - 1e-6).to(J)  # a joint on its limit cannot help
        A = r.A.reshape(B, *r.A.shape[-2:])
        A_pick = torch.where(probe_now.reshape(B)[pick, None, None], position_pinv(J * free.unsqueeze(-2)), A[pick])
        r.A = A.index_copy(0, pick, A_pick).view(r.A.shape)
        r.robot_moves = r.robot_moves + probe_now * n
        self.probed, r.stalled = self.probed + probe_now, r.stalled & ~probe_now


class LandingJacobian(ReachPart):
    """Eq. (28) with a curved local model: the first fine step uses the chosen model's Jacobian at
    the coarse landing v0 (midpoint: at (v0 + u) / 2) instead of its constant A (later steps
    refine that by Broyden). Needs the learner's `query_local` -> (theta0, A,
    jacobian_at(v [S, T, 4]) -> [S, T, 6, 4])."""

    def __init__(self, midpoint: bool = False):
        self.midpoint = bool(midpoint)

    def begin(self, r: ReachState, learner, criterion, theta_current):
        theta0, A, self.jacobian_at = learner.query_local(r.u, criterion, theta_current)
        return theta0, A

    def before_step(self, r: ReachState) -> None:
        if r.k == 1:
            r.A = self.jacobian_at((r.v + r.u) / 2 if self.midpoint else r.v)


class Backtrack(ReachPart):
    """Eq. (28) guarded: a fine step that made the image error worse is halved, up to `times` times
    (masked: a real arm moves only where it is worse), and undone if still worse after the last
    halving (the arm goes back, one more move)."""

    def __init__(self, times: int):
        self.times = int(times)

    def after_move(self, r: ReachState) -> None:
        plant, theta, v, x = r.plant, r.theta, r.v, r.x
        err = (r.u - v).norm(dim=-1)
        step = r.step
        for b in range(self.times + 1):
            worse = (r.u - r.v_new).norm(dim=-1) > err
            r.robot_moves = r.robot_moves + worse
            pick = worse.unsqueeze(-1)
            if b == self.times:
                r.tried, r.v_tried = r.new, r.v_new
                r.new, r.v_new, r.x_new = (torch.where(pick, theta, r.new), torch.where(pick, v, r.v_new),
                                           torch.where(pick, x, r.x_new))
                r.outside = r.outside & ~worse
                break
            step = torch.where(pick, step / 2, step)
            half, half_out = plant.command(theta + step)
            v_half, x_half = plant.observe(half)
            r.new, r.v_new, r.x_new = (torch.where(pick, half, r.new), torch.where(pick, v_half, r.v_new),
                                       torch.where(pick, x_half, r.x_new))
            r.outside = torch.where(worse, half_out, r.outside)


class Broyden(ReachPart):
    """Eq. (28) refined: each reach updates its own copy of A from the move it just tried, kept or
    undone (Broyden's secant update: Eq. 26 at `rate`, 1 by default; ksom: Eq. 12's step at
    eta_a); the network is not changed."""

    def __init__(self, rate: float = 1.0):
        self.rate = float(rate)

    def learn(self, r: ReachState) -> None:
        r.A = broyden_update(r.A, r.tried - r.theta, r.v_tried - r.v, rate=self.rate)


# ---------------------------------------------------------------------------------------- helpers
def probe_jacobian(plant: UnitPlant, theta: torch.Tensor, v: torch.Tensor, delta: float,
                   central: bool = False) -> torch.Tensor:
    """The image Jacobian du/dtheta [..., 4, n] at theta [..., n] (seen at v [..., 4]) by one
    small move of each joint in turn (n robot moves), each towards the inside of its range.
    central: a move of delta each way instead (2n moves, v unused): the curvature's error cancels,
    so delta may be large against a noisy sensor's error (kept inside the limits: the step
    shrinks for a joint nearer its limit than delta)."""
    n = theta.shape[-1]
    sign = torch.where(theta > 0, -1.0, 1.0).to(theta)
    cols = []
    for i in range(n):  # one move per joint: n is the arm's, not a batch axis
        if central:
            d = torch.minimum(torch.full_like(theta[..., i], delta), 1 - theta[..., i].abs()).clamp_min(1e-3)
            up, down = theta.clone(), theta.clone()
            up[..., i], down[..., i] = up[..., i] + d, down[..., i] - d
            v_up, _ = plant.observe(up.clamp(-1, 1))
            v_down, _ = plant.observe(down.clamp(-1, 1))
            cols.append((v_up - v_down) / (2 * d).unsqueeze(-1))
            continue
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


def free_step(theta: torch.Tensor, step: torch.Tensor, tol: float = 1e-9) -> torch.Tensor:
    """Drop the components of a step that push a joint already on its limit further out, so one
    blocked joint does not freeze the others (then scale with step_into_limits): [..., 6]."""
    # (theta >= 1 - tol and step > 0) or (theta <= -1 + tol and step < 0), in two ops (exact: sign is +-1 or 0)
    blocked = theta * step.sign() >= 1 - tol
    return step.masked_fill(blocked, 0.0)


def step_into_limits(theta: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """The largest alpha in [0, 1] with theta + alpha step inside [-1, 1] (theta inside): [...].
    Scaling the whole step keeps its direction, unlike a per-joint clamp."""
    room = torch.copysign(torch.ones_like(step), step) - theta  # signed distance to the limit along each joint
    ratio = torch.where(step.abs() > 1e-12, room / step, 1.0)  # (a step of 0 never binds, whatever its sign)
    return ratio.clamp(0.0, 1.0).amin(dim=-1)


__all__ = ["ReachState", "ReachPart", "reach", "LandingJacobian", "LimitAware", "StallWatch", "Probe", "Backtrack",
           "Broyden", "probe_jacobian", "position_pinv", "free_step", "step_into_limits"]
