"""Trajectory tracking (paper §4.5, §5.3.2-5.3.3): every seed and criterion of one path in one
pass, and the trajectory metrics of results.json (continuity, closing gap, lap drift).

Two modes, both sequential over the points and tensor ops over the batch B = criteria x seeds
(the learner's state is replicated once per criterion, so online learning stays per criterion):

- ``reach`` (the paper's protocol, and sc_paper's reproduction): every point is a full reach
  (coarse move Eq. (27), or Eqs. (32)-(33) with the neighbourhood, then fine moves Eq. (28)) from
  where the arm was left, with the learner's own online learning (`adapt`).
- ``track`` (sc's default): the network chooses the branch at the first point and supplies the
  first guess; after that, a point near the arm starts from where the arm *is*:

    start  the criterion chooses among the winner's coarse outputs theta^j + A^j (u_t - v^j)
           (sc: around each sub-cluster's image anchor, limit-aware; the criterion judges these
           answers, not the centres), leaving out answers within `start_room` of a joint limit;
           a coarse move there, J measured by one small move of each joint (`probe_start`), and
           `start_fine_steps` Newton moves: the arm is on the path.
    J      the image Jacobian du/dtheta [4, 6] of this path: refined by Broyden's secant update
           from every move the arm makes (forward direction, so self-motion teaches it too), and
           re-measured by joint probes every `probe_every` points (0: Broyden alone).
    move 0 dtheta = A (u_t - v) + N pull + N back,  A = pinv3(J) weighted away from the limits
           (a joint within `margin` of a limit and heading for it counts less, 0 on it), N = the
           null space of J: a Newton step to the target plus self-motion that does not move the
           image to first order: `pull` (gain, capped at `pull_max_rad` per joint) towards the
           configuration the path started in (reference=start: a fixed potential, so the
           configuration is a function of the position and closed paths close; reference=network:
           the network's coarse output in the arm's branch, found from answer to answer along the
           path), and `back` inside `margin` of the limits. The whole move is capped at
           `step_max_rad` per joint and kept inside the limits.
    fine   dtheta = A (u_t - v), `fine_steps` times (Eq. (28) with the path's J); online learning
           applies Eq. (26) to the sub-cluster the arm is in from the first fine move.

  A target farther than `far_px` from where the arm is seen (a jump in the path, or a point the
  arm could not follow) takes the network's coarse move by the criterion instead (the branch is
  chosen anew), and J restarts from the network's A.

The learner only commands joint angles and reads pixels: no model Jacobian.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import torch

from .criteria import Candidates, Criterion, choose, condition_number, get_criterion
from .errors import ConfigError
from .linalg import mat_vec
from .learners.base import ReachResult, secant_gain
from .learners.reach import free_step, position_pinv, probe_jacobian, step_into_limits
from .metrics import concat_targets, criterion_report, reach_errors

MODES = ("track", "reach")
JACOBIANS = ("path", "network", "probe")


@dataclass
class TrackOptions:
    """Options of `track_path` (the entry point's `tracking.*`)."""

    mode: str = "track"  # track | reach (see the module docstring)
    far_px: float = 5.0  # track: a target farther than this from the arm (px, 4-D) takes a coarse move
    pull: float = 0.5  # track: gain of the null-space pull towards the branch's coarse output
    pull_max_rad: float = 0.02  # track: the largest joint change one pull may make (rad)
    jacobian: str = "path"  # track: path (carried along the path, Broyden) | network (branch's A at every point)
    reference: str = "start"  # track: the pull's target: start (the first point's configuration) | network (the branch's answer)
    follow_rate: float = 0.0  # track, reference=start: per point, the potential's centre moves this fraction towards the branch's answer
    follow: str = "chain"  # track: the branch goes from answer to answer (chain) | from the arm's configuration (arm)
    branch_radius: float = 2.0  # track: the arm is in a branch while its coarse output is within this x K of it
    margin: float = 0.1  # track: the pull's target is kept this far (normalised) inside the joint limits
    start_fine_steps: int = 5  # track: fine moves that bring the arm onto the path at its first point
    probe_every: int = 4  # track: measure J by joint probes every this many points too (0: never; 6 moves each)
    probe_start: bool = True  # track: measure J once at the first point (6 small joint moves) instead of the network's A
    step_max_rad: float = 0.1  # track: the largest joint change one tracking move may make (rad)
    start_room: float = 0.2  # track: the first point's answer is kept this far (normalised) from every joint limit
    rehearse: bool = False  # track: choose the start branch among those the network can follow along the path
    rehearse_jump: float = 1.0  # track: a start branch is viable when its rehearsed chain never jumps more (normalised)
    secant_min: float = 1e-3  # track: moves much shorter than this (normalised) hardly change J (soft gate)
    neighbourhood: bool = True  # reach: Eqs. (32)-(33) (learner.query_neighbourhood)
    sigma: float = 1.0  # reach: h_gamma spread of Eq. (33), lattice units

    def check(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"tracking.mode {self.mode!r} not supported. Available: {', '.join(MODES)}")
        if self.reference not in ("start", "network"):
            raise ConfigError(f"tracking.reference {self.reference!r} not supported. Available: start, network")
        if self.follow not in ("chain", "arm"):
            raise ConfigError(f"tracking.follow {self.follow!r} not supported. Available: chain, arm")
        if self.jacobian not in JACOBIANS:
            raise ConfigError(f"tracking.jacobian {self.jacobian!r} not supported. Available: {', '.join(JACOBIANS)}")
        if self.probe_every < 0:
            raise ConfigError(f"tracking.probe_every must be >= 0, got {self.probe_every}")
        if self.start_fine_steps < 0:
            raise ConfigError(f"tracking.start_fine_steps must be >= 0, got {self.start_fine_steps}")
        for name in ("far_px", "pull", "pull_max_rad", "sigma", "margin", "start_room", "follow_rate", "branch_radius", "rehearse_jump", "step_max_rad", "secant_min"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0) or (name == "sigma" and v == 0):
                raise ConfigError(f"tracking.{name} must be a finite number {'> 0' if name == 'sigma' else '>= 0'}, got {v}")


# ---------------------------------------------------------------------------------------------
# the batch: criteria x seeds
# ---------------------------------------------------------------------------------------------
def replicate(learner, n: int):
    """`learner` repeated n times along the seed axis (criterion-major: row b = c S + s), so each
    criterion learns online on its own copy (Learner.replicate)."""
    return learner.replicate(n)


def batched_criterion(criteria: Sequence[Criterion], n_seeds: int, device) -> Criterion:
    """One criterion for the batch B = len(criteria) x n_seeds: row b scores by criteria[b // S]."""
    fns = [get_criterion(c) for c in criteria]
    if len(fns) == 1:
        return fns[0]
    which = torch.arange(len(fns), device=device).repeat_interleave(n_seeds)  # [B]

    def score(c):
        s = torch.stack([f(c) for f in fns])  # [n, B, ...]
        idx = which.view(1, -1, *([1] * (s.dim() - 2))).expand(1, *s.shape[1:])
        return s.gather(0, idx).squeeze(0)

    return score


def criterion_name(c: Criterion) -> str:
    return c if isinstance(c, str) else getattr(c, "__name__", "custom")


# ---------------------------------------------------------------------------------------------
# the network's answer in the arm's own branch
# ---------------------------------------------------------------------------------------------
def branch_candidates(learner, u: torch.Tensor):
    """Every coarse output of the winner for u [B, T, 4] (unit), linearised as the learner does
    (sc: around each sub-cluster's image anchor v^j, kept inside the limits; sc_paper: around
    w_mu, Eq. (27)), with only sc's `min_moves` filter (the others choose among branches, this
    follows one): -> theta0 [B, T, C, 6], A [B, T, C, 6, 4], mask [B, T, C], mu [B, T]."""
    mu = learner.winner_live(u)
    th = learner.gather_neuron("theta", mu)
    A = learner.gather_neuron("A", mu)
    C = th.shape[-2]
    mask = torch.arange(C, device=u.device) < learner.gather_neuron("count", mu).unsqueeze(-1)
    if getattr(learner, "anchor", False) and "v" in learner.state:
        anchor = learner.gather_neuron("v", mu)  # [B, T, C, 4]
    else:
        anchor = learner.gather_neuron("w", mu).unsqueeze(-2)
    offset = learner.limit_scaled(th, mat_vec(A, u.unsqueeze(-2) - anchor))
    return th + offset, A, learner.trained_only(mask, mu), mu


def _pick(x: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """x [B, T, C, ...] at j [B, T] -> [B, T, ...]."""
    index = j.view(*j.shape, 1, *([1] * (x.dim() - 3))).expand(*j.shape, 1, *x.shape[3:])
    return torch.gather(x, 2, index).squeeze(2)


def broyden_forward(J: torch.Tensor, dtheta: torch.Tensor, dv: torch.Tensor, soft: float = 0.0) -> torch.Tensor:
    """Broyden's update of an image Jacobian J [..., 4, n] from one move: J + r (dv - J dtheta)
    dtheta^T / ||dtheta||^2 with r = ||dtheta||^2 / (||dtheta||^2 + soft^2) (moves much shorter
    than `soft` are mostly measurement error and hardly change J), skipped where the move was too
    small to measure."""
    d2 = dtheta.square().sum(-1)
    g = secant_gain(dtheta) * (d2 / (d2 + soft ** 2) if soft > 0 else 1.0)
    err = g.unsqueeze(-1) * (dv - mat_vec(J, dtheta))
    return J + err.unsqueeze(-1) * dtheta.unsqueeze(-2)


def online_update(learner, mu: torch.Tensor, j: torch.Tensor, dtheta, dv, rate: float) -> None:
    """Online learning while tracking: Eq. (26) on the sub-cluster the arm is in (mu, j) [B, T]
    from a fine move (dtheta [B, T, 6], dv [B, T, 4]) (SubclusterSOM.update_jacobian)."""
    learner.update_jacobian(mu, j, dtheta, dv, rate)


# ---------------------------------------------------------------------------------------------
# the tracking loop
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def track_path(learner, uplant, u_px: torch.Tensor, x_target: Optional[torch.Tensor], criteria: Sequence[Criterion],
               fine_steps: int = 1, online: bool = True, options: Optional[TrackOptions] = None,
               closed: bool = False):
    """Follow the targets u_px [P, 4] px (seen positions of x_target [P, 3] m, or None) in order
    with every seed of `learner` and every criterion at once, from the zero configuration.
    -> {criterion: (reach_errors dict of [k+1, S, P] tensors, theta [S, P, 6] rad, extra)}
    where extra = {"coarse": [S, P] bool (a coarse move was taken)}."""
    opt = options or TrackOptions()
    opt.check()
    if fine_steps < 0:
        raise ConfigError(f"fine_steps must be >= 0, got {fine_steps}")
    plant, norm = uplant.plant, uplant.norm
    dev, dt = plant.device, plant.dtype
    S, Nc = learner.n_seeds, len(criteria)
    B = S * Nc
    net = replicate(learner, Nc) if Nc > 1 else replicate(learner, 1)
    crit = batched_criterion(criteria, S, dev)
    u_px = u_px.to(device=dev, dtype=dt)
    u_all = norm.u_to_unit(u_px)  # [P, 4]
    u_half = norm.u_half.to(device=dev, dtype=dt)
    x_ref = x_target.to(device=dev, dtype=dt) if x_target is not None else torch.full((u_px.shape[0], 3), float("nan"), device=dev, dtype=dt)
    theta = norm.theta_to_unit(torch.zeros(B, 1, plant.n_joints, device=dev, dtype=dt))
    if opt.mode == "reach":
        parts, coarse = _reach_loop(net, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half)
        branch_d = torch.zeros(coarse.shape, device=dev, dtype=dt)
    else:
        parts, coarse, branch_d = _track_loop(net, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half,
                                              closed)
    errors = concat_targets(parts)
    out = {}
    for c_i, c in enumerate(criteria):
        rows = slice(c_i * S, (c_i + 1) * S)
        e = {k: (v[:, rows] if v.dim() >= 3 and k not in ("theta_final", "robot_moves") else v[rows]) for k, v in errors.items()}
        theta_rad = norm.theta_from_unit(e["theta_final"])
        out[criterion_name(c)] = (e, theta_rad, {"coarse": coarse[rows], "branch_distance": branch_d[rows]})
    return out


def _reach_loop(net, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half):
    """The paper's protocol: a full reach per point from where the arm was left."""
    B = theta.shape[0]
    query = None
    if opt.neighbourhood and hasattr(net, "query_neighbourhood"):
        query = lambda uu, cr, tc: net.query_neighbourhood(uu, cr, tc, sigma=opt.sigma)
    parts = []
    for p in range(u_all.shape[0]):
        u = u_all[p].expand(B, 1, -1)
        result = net.reach(u, uplant, crit, theta, fine_steps, query=query)
        if online:
            net.adapt(u, result, uplant, crit, theta)
        parts.append(reach_errors(result, x_ref[p:p + 1], u_px[p:p + 1], u_half))
        theta = result.theta[-1]
    coarse = torch.ones(B, u_all.shape[0], dtype=torch.bool, device=u_all.device)
    return parts, coarse


def _limited(theta: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """A step kept inside the joint limits (blocked components dropped, the rest scaled)."""
    step = free_step(theta, step)
    return step * step_into_limits(theta, step).unsqueeze(-1)


def _capped(step: torch.Tensor, cap: torch.Tensor) -> torch.Tensor:
    """step [.., 6] scaled (direction kept) so no joint changes more than cap [6] (unit)."""
    return step * (cap / step.abs().clamp_min(1e-12)).amin(dim=-1, keepdim=True).clamp(max=1.0)


def _newton_step(J: torch.Tensor, theta: torch.Tensor, du: torch.Tensor, margin: float):
    """The joint step for an image error du with J [.., 4, 6], weighted away from the limits
    (joint-limit weighted least norm, after Chan & Dubey 1995): a joint within `margin` of a limit
    and heading for it has its column of J scaled by its distance to the limit / margin (0 on the
    limit: taken out), so the others make up for it. -> (step [.., 6], A [.., 6, 4], J used)."""
    step = mat_vec(position_pinv(J), du)
    room = ((1 - theta.abs()) / max(margin, 1e-6)).clamp(0.0, 1.0)
    heading = (theta * step) > 0
    w = torch.where(heading, room, torch.ones_like(room)).clamp_min(0.0)
    Jw = J * w.unsqueeze(-2)
    A = w.unsqueeze(-1) * position_pinv(Jw)
    return mat_vec(A, du), A, Jw


def rehearse(net, u_all: torch.Tensor, start: torch.Tensor, start_mask: torch.Tensor, closed: bool = False):
    """Follow every candidate branch along the whole path in the network alone (no robot move):
    from each coarse output start [B, C, 6] of the first target, to the nearest coarse output of
    the next target's winner, and so on. -> (the largest such jump of each chain [B, C], inf
    where start_mask [B, C] is False: a branch the path leads out of (a joint limit, the arm's
    reach) has no answer near the last one, so its chain jumps; and for a closed path whether the
    chain comes back to the answer it started from [B, C] bool, else all True)."""
    B = start.shape[0]
    cur, worst = start, torch.zeros(start.shape[:-1], device=start.device, dtype=start.dtype)
    order = list(range(1, u_all.shape[0])) + ([0] if closed else [])
    for p in order:
        th, _, mask, _ = branch_candidates(net, u_all[p].expand(B, 1, -1))
        d = torch.cdist(cur, th[:, 0]).masked_fill(~mask[:, 0].unsqueeze(1), float("inf"))  # [B, C, Cw]
        d_min, j = d.min(dim=-1)
        if p > 0:
            worst = torch.maximum(worst, d_min)
        cur = torch.gather(th[:, 0], 1, j.unsqueeze(-1).expand(*j.shape, th.shape[-1]))
    closes = (cur - start).norm(dim=-1) < 1e-4 if closed else torch.ones_like(start_mask)
    return worst.masked_fill(~start_mask, float("inf")), closes & start_mask


def start_branch(worst: torch.Tensor, closes: torch.Tensor, mask: torch.Tensor, jump: float) -> torch.Tensor:
    """Which start candidates [B, C] the criterion may choose among: those whose chain closes and
    never jumps more than `jump`; else (none such) the closing one(s) with the smallest worst jump;
    else the one(s) with the smallest worst jump overall."""
    inf = torch.full_like(worst, float("inf"))
    good = mask & closes & (worst <= jump)
    w_close = torch.where(mask & closes, worst, inf)
    best_close = mask & closes & (w_close <= w_close.amin(-1, keepdim=True))
    w_all = torch.where(mask, worst, inf)
    best = mask & (w_all <= w_all.amin(-1, keepdim=True))
    any_ = lambda m: m.any(-1, keepdim=True)
    return torch.where(any_(good), good, torch.where(any_(best_close), best_close, best))


def _settle(uplant, theta, v, x, theta0, u, steps: int, probe_step: float, margin: float, soft: float, J0):
    """The first point: the coarse move to theta0 [B, 1, 6], then (probe_step > 0) the image
    Jacobian measured there by one small move of each joint, then `steps` Newton moves with it,
    refined by Broyden. -> (ReachResult with steps + 1 entries, J [B, 1, 4, 6])."""
    cmd, outside = uplant.command(theta0)
    v, x = uplant.observe(cmd)
    theta = cmd
    moves = torch.ones(theta.shape[:-1], device=theta.device, dtype=theta.dtype)
    J = J0
    if probe_step > 0:
        J = probe_jacobian(uplant, theta, v, probe_step)
        moves = moves + theta.shape[-1]
    thetas, vs, xs, outs = [theta], [v], [x], [outside]
    for _ in range(steps):
        step, _, _ = _newton_step(J, theta, u - v, margin)
        cmd, outside = uplant.command(theta + _limited(theta, step))
        v_new, x_new = uplant.observe(cmd)
        J = broyden_forward(J, cmd - theta, v_new - v, soft)
        theta, v, x = cmd, v_new, x_new
        thetas.append(theta), vs.append(v), xs.append(x), outs.append(outside)
        moves = moves + 1
    return ReachResult(torch.stack(thetas), torch.stack(vs), torch.stack(xs), torch.stack(outs), moves), J


def _track_loop(net, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half, closed=False):
    norm = uplant.norm
    B, n = theta.shape[0], theta.shape[-1]
    dev, dt = theta.device, theta.dtype
    eye = torch.eye(n, device=dev, dtype=dt)
    pull_max = (opt.pull_max_rad / norm.theta_half.to(device=dev, dtype=dt))  # [6] unit
    step_max = (opt.step_max_rad / norm.theta_half.to(device=dev, dtype=dt))  # [6] unit
    eta_a = float(net.schedules.pairs["eta_a"][1]) if online else 0.0
    K = float(getattr(net, "K", 1.0))
    v, x = uplant.observe(theta)
    J = torch.zeros(B, 1, 4, n, device=dev, dtype=dt)
    parts, coarse, branch_d = [], [], []
    for p in range(u_all.shape[0]):
        u = u_all[p].expand(B, 1, -1)
        th_crit, A_crit = net.query(u, crit, theta)  # the criterion's coarse output (sc: all its filters)
        th_br, A_br, mask, mu = branch_candidates(net, u)
        # the branch: from the last point's answer (the chain, opt.follow="chain") or from the
        # arm's configuration ("arm") to the nearest answer of this target's winner
        d = (th_br - (chain if opt.follow == "chain" and p > 0 else theta).unsqueeze(-2)).norm(dim=-1)
        d_min, j = d.masked_fill(~mask, float("inf")).min(dim=-1)  # [B, 1]
        ref = _pick(th_br, j)
        same = ((ref - theta).norm(dim=-1) < opt.branch_radius * K).unsqueeze(-1) | (opt.follow == "chain")
        if p == 0:  # onto the path, in a branch the network can follow along the whole path
            th_all, A_all, mask, _ = branch_candidates(net, u)
            # answers within `start_room` of a joint limit are left out (where another is further in):
            # a branch that starts at a limit has the least room to follow the path
            roomy = mask & ((1 - th_all.abs()).amin(dim=-1) >= opt.start_room)
            viable = torch.where(roomy.any(-1, keepdim=True), roomy, mask)
            if opt.rehearse:
                worst, closes = rehearse(net, u_all, th_all[:, 0], mask[:, 0], closed)  # [B, C]
                viable = start_branch(worst, closes, viable[:, 0], opt.rehearse_jump).unsqueeze(1)
            cond = condition_number(A_all)
            # the criterion judges the answers for this target (coarse outputs), not the centres
            beta = choose(Candidates(th_all, th_all, A_all, viable, cond, theta), crit)  # [B, 1]
            result, J = _settle(uplant, theta, v, x, _pick(th_all, beta), u, max(opt.start_fine_steps, fine_steps),
                                getattr(net, "probe_step", 0.01) if opt.probe_start else 0.0, opt.margin, opt.secant_min,
                                position_pinv(_pick(A_all, beta)))
            result = ReachResult(*(t[-(fine_steps + 1):] for t in (result.theta, result.v, result.x, result.outside)),
                                 result.robot_moves)
            parts.append(reach_errors(result, x_ref[:1], u_px[:1], u_half))
            coarse.append(torch.ones(B, 1, dtype=torch.bool, device=dev))
            branch_d.append(torch.zeros(B, 1, device=dev, dtype=dt))
            theta, v, x = result.theta[-1], result.v[-1], result.x[-1]
            chain = _pick(th_all, beta)
            home = theta
            continue
        far = ((u - v) * u_half).norm(dim=-1) > opt.far_px
        f4 = far[..., None, None]
        if opt.jacobian == "network":
            J = torch.where(f4, J, position_pinv(_pick(A_br, j)))
        reprobe = opt.jacobian == "probe" or (opt.probe_every > 0 and p % opt.probe_every == 0)
        if reprobe:  # J measured where the arm is: one small move of each joint (n extra moves)
            J = probe_jacobian(uplant, theta, v, getattr(net, "probe_step", 0.01))
        J = torch.where(f4, position_pinv(A_crit), J)
        step, A, Jw = _newton_step(J, theta, u - v, opt.margin)  # [B, 1, 6], [B, 1, 6, 4]
        N = eye - position_pinv(J) @ J  # J's null space: self-motion
        # the pull's target: the branch's coarse output (none where the arm has left every branch
        # of the winner), kept `margin` inside the limits; and, uncapped by pull_max, the way
        # back inside the margin for a joint outside it (limit avoidance in the null space)
        if opt.reference == "start":  # a potential: the configuration the path started in, drifting
            home = home + opt.follow_rate * (ref - home)  # towards the branch's answers at follow_rate
            ref = home
        ref = ref.clamp(-1 + opt.margin, 1 - opt.margin)
        pull = _capped(opt.pull * same * mat_vec(N, ref - theta), pull_max)
        back = mat_vec(N, theta.clamp(-1 + opt.margin, 1 - opt.margin) - theta)
        step = _limited(theta, _capped(step + pull + back, step_max))
        target = torch.where(far.unsqueeze(-1), th_crit, theta + step)
        chain = torch.where(far.unsqueeze(-1), th_crit, ref)  # a coarse move starts the chain anew
        home = torch.where(far.unsqueeze(-1), th_crit, home)
        cmd, outside = uplant.command(target)
        v_new, x_new = uplant.observe(cmd)
        J = torch.where(f4, J, broyden_forward(J, cmd - theta, v_new - v, opt.secant_min))
        theta, v, x = cmd, v_new, x_new
        thetas, vs, xs, outs = [theta], [v], [x], [outside]
        for k in range(fine_steps):
            step, _, _ = _newton_step(J, theta, u - v, opt.margin)
            cmd, outside = uplant.command(theta + _limited(theta, _capped(step, step_max)))
            v_new, x_new = uplant.observe(cmd)
            dtheta, dv = cmd - theta, v_new - v
            J = broyden_forward(J, dtheta, dv, opt.secant_min)
            if online and k == 0:  # Eq. (26) on the sub-cluster the arm is in, as the paper learns online
                online_update(net, mu, j, dtheta, dv, eta_a)
            theta, v, x = cmd, v_new, x_new
            thetas.append(theta), vs.append(v), xs.append(x), outs.append(outside)
        moves = torch.full((B, 1), 1.0 + fine_steps + (n if reprobe else 0), device=dev, dtype=dt)
        result = ReachResult(torch.stack(thetas), torch.stack(vs), torch.stack(xs), torch.stack(outs), moves)
        parts.append(reach_errors(result, x_ref[p:p + 1], u_px[p:p + 1], u_half))
        coarse.append(far)
        branch_d.append(mat_vec(N, ref - theta).norm(dim=-1))
    return parts, torch.cat(coarse, dim=1), torch.cat(branch_d, dim=1)


# ---------------------------------------------------------------------------------------------
# metrics of a trajectory
# ---------------------------------------------------------------------------------------------
def joint_steps(theta: torch.Tensor) -> torch.Tensor:
    """theta [S, P, 6] rad -> the largest joint change between consecutive points [S, P-1] rad."""
    return (theta[:, 1:] - theta[:, :-1]).abs().amax(dim=-1)


def revisits(points: torch.Tensor, tol_m: float = 1e-4) -> List[tuple]:
    """Pairs (i, j), j > i + 1, of one pass over a path whose targets coincide (within tol_m)."""
    d = torch.cdist(points.to(torch.float64), points.to(torch.float64))
    i, j = torch.nonzero(torch.triu(d <= tol_m, diagonal=2), as_tuple=True)
    return list(zip(i.tolist(), j.tolist()))


def is_closed(points: torch.Tensor) -> bool:
    """A path is closed when its end is as near its start as its consecutive points are."""
    if points.shape[0] < 3:
        return False
    steps = (points[1:] - points[:-1]).norm(dim=-1)
    return bool((points[-1] - points[0]).norm() <= 1.5 * steps.max())


def trajectory_report(errors, theta: torch.Tensor, extra: Dict, report_step: int, points_one_lap: torch.Tensor,
                      laps: int, closed: bool) -> Dict:
    """The results.json block of one trajectory task and criterion (DESIGN.md schema).
    theta [S, P, 6] rad (P = laps x points per lap); points_one_lap [P1, 3] m."""
    r = criterion_report(errors, report_step)
    k = r["report_step"]
    mm = errors["cartesian_mm"][k]
    r["cartesian_mm"]["max"] = float(mm.max())
    r["pixel"]["max"] = float(errors["pixel"][k].max())
    S, P = theta.shape[:2]
    if P > 1:
        js = joint_steps(theta)
        r["max_joint_step_rad"] = float(js.max())
        r["max_joint_step_rad_per_seed"] = [float(v) for v in js.amax(dim=1)]
        r["joint_steps_over_7deg"] = int((js > math.radians(7)).sum())
    else:
        r["max_joint_step_rad"], r["max_joint_step_rad_per_seed"], r["joint_steps_over_7deg"] = 0.0, [0.0] * S, 0
    P1 = points_one_lap.shape[0]
    pairs = [(0, P - 1)] if closed else []
    pairs += [(i, j) for i, j in revisits(points_one_lap)]
    if pairs:
        i = torch.tensor([a for a, _ in pairs], device=theta.device)
        j = torch.tensor([b for _, b in pairs], device=theta.device)
        gap = (theta[:, i] - theta[:, j]).abs().amax(dim=-1)  # [S, pairs]
        r["closing_gap_rad"] = float(gap.max())
        r["closing_gap_rad_per_seed"] = [float(v) for v in gap.amax(dim=1)]
    if laps > 1:
        first, last = theta[:, :P1], theta[:, (laps - 1) * P1:]
        drift = (first - last).abs().amax(dim=-1)  # [S, P1]
        r["lap_drift_rad"] = float(drift.max())
        r["lap_drift_rad_per_seed"] = [float(v) for v in drift.amax(dim=1)]
        prev = theta[:, (laps - 2) * P1:(laps - 1) * P1]
        r["lap_drift_last_two_laps_rad"] = float((prev - last).abs().amax())
    r["robot_moves_per_point"] = r.pop("robot_moves_per_query")
    r["coarse_moves_per_point"] = float(extra["coarse"].to(torch.float64).mean())
    return r
