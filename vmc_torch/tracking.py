"""Trajectory tracking (paper §4.5, §5.3.2-5.3.3): every seed and criterion of one path in one
pass, and the trajectory metrics of results.json (continuity, closing gap, lap drift).

Two modes, both sequential over the points and tensor ops over the batch B = criteria x seeds
(the learner's state is replicated once per criterion, so online learning stays per criterion):

- ``reach`` (the paper's protocol, and sc_paper's reproduction): every point is a full reach
  (coarse move Eq. (27), or Eqs. (32)-(33) with the neighbourhood, then fine moves Eq. (28)) from
  where the arm was left, with the learner's own online learning (`adapt`).
- ``track`` (sc's default): the network chooses the branch at the first point and supplies the
  first guess; after that, the arm servos from where it *is*, in that branch, to the end:

    start  the path is known before the first move: each of the winner's coarse outputs
           theta^j + A^j (u_0 - v^j) (sc: around each sub-cluster's image anchor, limit-aware)
           is followed along the whole path in the learnt model alone (`predict_paths`: the
           tracking move below with J = pinv3(A^k) of the nearest answer); the criterion chooses
           among the candidates whose predicted path keeps `start_room_min` from every limit, is
           conditioned within `start_cond_ratio` x the best candidate's and never leaves the
           network's answers (start=predict; the metrics say which and why: START_REASONS);
           a coarse move there, J measured by joint probes (`probe_start`), and
           `start_fine_steps` Newton moves: the arm is on the path.
    J      the image Jacobian du/dtheta [4, 6] of this path: refined by Broyden's secant update
           from the arm's moves, and re-measured by joint probes every `probe_every` points.
    move   dtheta = A (u_t - v) + N pull + N back,  A = pinv3(J) weighted away from the limits
           (a joint within `margin` of a limit and heading for it counts less, 0 on it), N = the
           null space of J: a Newton step to the target plus self-motion that does not move the
           image to first order: `pull` (capped at `pull_max_rad` per joint) towards the
           configuration the path started in (reference=start: a fixed potential, so the
           configuration is a function of the position and closed paths close), and `back`
           (capped at `back_max_rad`) inside `margin` of the limits, before one is reached. The
           whole move is capped at `step_max_rad` per joint and kept inside the limits.
    fine   dtheta = A (u_t - v), `fine_steps` times (Eq. (28) with the path's J); online learning
           applies Eq. (26) to the sub-cluster the arm is in from the first fine move.
    miss   a target farther than `far_px` from where the arm is seen is servoed back to in the
           same branch: J probed, then up to `recover_steps` trust-region Newton moves (counted:
           recovered_points). Only with branch_change=true does a point still missed take the
           network's coarse move by the criterion (a new branch; counted: coarse_moves).
    noise  on a sensor with noise (`noise_px`, by default the plant's own, whole-pixel rounding
           included) where the arm is seen is a fixed-gain estimate (`filter_gain`: it moves with
           the commanded joints by J dtheta, then takes that share of each look's innovation),
           probes move each joint `noisy_probe_step` both ways (central differences, large
           against the noise) and J moves `noisy_probe_blend` of the way to each; Broyden learns
           only from displacements `secant_snr` look errors long whose innovation the noise does
           not explain (`reject_snr`); online learning weighs a fine move by its signal to noise.

The learner only commands joint angles and reads pixels: no model Jacobian.

A plant that can fail to see its LED (vmc_torch.render.RenderedUnitPlant: hidden by the arm or
out of frame) counts its unseen looks per batch row (`_Sight`). An unseen look is never a number:
where the arm is seen carries on as the estimate's prediction (J dtheta), neither Broyden, nor
the probes' J, nor online learning learns from it (reach mode: the point's `adapt` is undone for
that seed), and a point with an unseen look for any seed is marked (extra["unseen"]) and left out
of the path's error statistics (`seen_points`, trajectory_report's "occlusion").
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence

import torch

from .criteria import Candidates, Criterion, choose, condition_number, get_criterion
from .errors import ConfigError, DataError
from .linalg import mat_vec
from .learners.base import ReachResult, secant_gain
from .learners.reach import free_step, position_pinv, probe_jacobian, step_into_limits
from .metrics import TARGET_DIM, concat_targets, criterion_report, reach_errors, summarise

MODES = ("track", "reach")
JACOBIANS = ("path", "network", "probe")
STARTS = ("predict", "chain", "criterion")


@dataclass
class TrackOptions:
    """Options of `track_path` (the entry point's `tracking.*`)."""

    mode: str = "track"  # track | reach (see the module docstring)
    far_px: float = 5.0  # track: a target farther than this from the arm (px, 4-D) takes a coarse move
    pull: float = 0.5  # track: gain of the null-space pull towards the branch's coarse output
    pull_max_rad: float = 0.02  # track: the largest joint change one pull may make (rad)
    jacobian: str = "path"  # track: path (carried along the path, Broyden) | network (the arm's sub-cluster's A at every point) | probe (measured at every point)
    reference: str = "start"  # track: the pull's target: start (the first point's configuration) | network (the branch's answer)
    follow_rate: float = 0.0  # track, reference=start: per point, the potential's centre moves this fraction towards the branch's answer
    branch_radius: float = 2.0  # track, start=predict: a predicted path that gets farther than this x K from every answer of a winner has left the network's branch
    margin: float = 0.1  # track: the pull's target is kept this far (normalised) inside the joint limits
    start_fine_steps: int = 5  # track: fine moves that bring the arm onto the path at its first point
    probe_every: int = 4  # track: measure J by joint probes every this many points too (0: never; 6 moves each)
    probe_start: bool = True  # track: measure J once at the first point (6 small joint moves) instead of the network's A
    back_max_rad: float = 0.03  # track: the largest joint change one move back inside `margin` may make (rad): a path that starts on a limit leaves it gradually
    step_max_rad: float = 0.06  # track: the largest joint change one tracking move may make (rad): a move and a fine move then change a joint by <= 0.12 rad (7 deg) a point
    start: str = "predict"  # track: the start branch: predict (among candidates whose predicted joint path stays clear, see predict_paths) | chain (whose chain of nearest answers never jumps) | criterion (the criterion alone)
    predict_stride: int = 2  # track, start=predict: the prediction steps this many points at a time (caps scaled with it)
    start_room_min: float = 0.05  # track, start=predict: a predicted path must keep this far (normalised) from every joint limit
    start_cond_ratio: float = 1.5  # track, start=predict: ... and its worst condition number within this factor of the best candidate's
    rehearse_jump: float = 1.0  # track, start=chain: a start branch is viable when its chain never jumps more (normalised)
    recover_steps: int = 3  # track: a missed point (farther than far_px) is servoed back to in the same branch: J probed, then up to this many trust-region moves
    branch_change: bool = False  # track: a point still missed after that may take a fresh coarse move into the criterion's branch (counted: coarse_moves_per_point)
    noise_px: float = -1.0  # track: the sensor's error per image coordinate (px; -1: the plant's own noise, with whole-pixel rounding's 1/12 px^2)
    filter_gain: float = 0.3  # track, noisy sensor: where the arm is seen = the estimate moved by J dtheta, plus this share of each look's innovation
    noisy_probe_step: float = 0.04  # track, noisy sensor: probes move each joint this far both ways (normalised; 2n moves), large against the noise
    noisy_probe_blend: float = 0.5  # track, noisy sensor: J moves this share of the way to each probe's measurement
    secant_snr: float = 10.0  # track, noisy sensor: Broyden learns from displacements at least this many look errors long (px, 4-D)
    reject_snr: float = 2.0  # track, noisy sensor: ... and only where the secant's innovation exceeds this many of the displacement's errors
    noisy_secant_rate: float = 0.5  # track, noisy sensor: ... at this rate
    secant_min: float = 1e-3  # track: moves much shorter than this (normalised) hardly change J (soft gate)
    neighbourhood: bool = True  # reach: Eqs. (32)-(33) (learner.query_neighbourhood)
    sigma: float = 1.0  # reach: h_gamma spread of Eq. (33), lattice units

    def check(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"tracking.mode {self.mode!r} not supported. Available: {', '.join(MODES)}")
        if self.reference not in ("start", "network"):
            raise ConfigError(f"tracking.reference {self.reference!r} not supported. Available: start, network")
        if self.start not in STARTS:
            raise ConfigError(f"tracking.start {self.start!r} not supported. Available: {', '.join(STARTS)}")
        if self.predict_stride < 1:
            raise ConfigError(f"tracking.predict_stride must be >= 1, got {self.predict_stride}")
        if self.recover_steps < 0:
            raise ConfigError(f"tracking.recover_steps must be >= 0, got {self.recover_steps}")
        if not math.isfinite(self.noise_px):
            raise ConfigError(f"tracking.noise_px must be a finite number (< 0: the plant's own), got {self.noise_px}")
        for name in ("filter_gain", "noisy_probe_blend", "noisy_secant_rate"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ConfigError(f"tracking.{name} must be in (0, 1], got {v}")
        if not 0 < self.noisy_probe_step <= 0.5:
            raise ConfigError(f"tracking.noisy_probe_step must be in (0, 0.5], got {self.noisy_probe_step}")
        if self.jacobian not in JACOBIANS:
            raise ConfigError(f"tracking.jacobian {self.jacobian!r} not supported. Available: {', '.join(JACOBIANS)}")
        if self.probe_every < 0:
            raise ConfigError(f"tracking.probe_every must be >= 0, got {self.probe_every}")
        if self.start_fine_steps < 0:
            raise ConfigError(f"tracking.start_fine_steps must be >= 0, got {self.start_fine_steps}")
        for name in ("far_px", "pull", "pull_max_rad", "sigma", "margin", "follow_rate", "branch_radius", "rehearse_jump",
                     "step_max_rad", "back_max_rad", "secant_min", "start_room_min", "start_cond_ratio", "secant_snr", "reject_snr"):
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
    if len(fns) == 1:  # as given: a learner that knows the criterion by name (ibvs) gets the name
        return criteria[0]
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


class _Sight:
    """Unseen looks per batch row [B, 1], for a plant that can fail to see (track(lead) and
    unseen_looks, vmc_torch.render.RenderedUnitPlant); any other plant sees every look (`on` False)."""

    def __init__(self, uplant, B: int, device):
        self.uplant = uplant
        self.on = hasattr(uplant, "track") and hasattr(uplant, "unseen_looks")
        if self.on:
            uplant.track((B, 1))
        self.zero = torch.zeros(B, 1, dtype=torch.long, device=device)

    def count(self) -> torch.Tensor:
        """[B, 1] long: the unseen looks of each row so far."""
        return self.uplant.unseen_looks.clone() if self.on else self.zero


def seen_points(errors: Dict[str, torch.Tensor], unseen: torch.Tensor):
    """A path's errors (a reach_errors dict, points on metrics.TARGET_DIM) at the points no seed
    had an unseen look at (unseen [S, P] bool; robot_moves kept whole: a cost, not an error).
    -> (errors there, kept point indices [P'], possibly none)."""
    keep = (~unseen.any(dim=0)).nonzero().squeeze(-1)
    return {k: v if k == "robot_moves" else v.index_select(TARGET_DIM[k], keep.to(v.device))
            for k, v in errors.items()}, keep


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
    where extra = {"coarse": [S, P] bool (a coarse move was taken), "branch_distance" [S, P]} and,
    mode=track, "recovered" [S, P] bool (a missed point servoed back to), "pixel_true" [S, P] px
    (noise-free: the plant's image of where the arm is vs the target) and "start" {candidate,
    reason (START_REASONS), n_candidates, n_viable, first_choice: [S]; room, cond: [S] of the
    taken candidate's predicted path} (start=predict)."""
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
    sight = _Sight(uplant, B, dev)
    if opt.mode == "reach":
        parts, coarse, unseen = _reach_loop(net, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt,
                                            u_half, sight)
        extra = {"coarse": coarse, "branch_distance": torch.zeros(coarse.shape, device=dev, dtype=dt), "unseen": unseen}
    else:
        parts, extra = _track_loop(net, learner, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half,
                                   closed, sight)
    if not sight.on:  # (a plant that sees every look: no occlusion keys)
        extra.pop("unseen")
    errors = concat_targets(parts)
    out = {}
    for c_i, c in enumerate(criteria):
        rows = slice(c_i * S, (c_i + 1) * S)
        e = {k: (v[:, rows] if v.dim() >= 3 and k not in ("theta_final", "robot_moves") else v[rows]) for k, v in errors.items()}
        theta_rad = norm.theta_from_unit(e["theta_final"])
        ex = {k: ({kk: vv[rows] for kk, vv in v.items()} if isinstance(v, dict) else v[rows]) for k, v in extra.items()}
        out[criterion_name(c)] = (e, theta_rad, ex)
    return out


def _reach_loop(net, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half, sight):
    """The paper's protocol: a full reach per point from where the arm was left. A point with an
    unseen look (sight) is marked, and its online update undone for that seed."""
    B = theta.shape[0]
    query = None
    if opt.neighbourhood and hasattr(net, "query_neighbourhood"):
        query = lambda uu, cr, tc: net.query_neighbourhood(uu, cr, tc, sigma=opt.sigma)
    parts, unseen = [], []
    for p in range(u_all.shape[0]):
        u = u_all[p].expand(B, 1, -1)
        n0 = sight.count()
        before = net.state_dict() if online and sight.on else None
        result = net.reach(u, uplant, crit, theta, fine_steps, query=query)
        if online:
            net.adapt(u, result, uplant, crit, theta)
        hidden = sight.count() > n0  # [B, 1]
        if before is not None and bool(hidden.any()):  # (one host sync a point: the plant renders on the host)
            from .render import restore_seeds

            restore_seeds(net.state, before, hidden[:, 0])
            net.state_changed()
        unseen.append(hidden)
        parts.append(reach_errors(result, x_ref[p:p + 1], u_px[p:p + 1], u_half))
        theta = result.theta[-1]
    coarse = torch.ones(B, u_all.shape[0], dtype=torch.bool, device=u_all.device)
    return parts, coarse, torch.cat(unseen, dim=1)


def _limited(theta: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """A step kept inside the joint limits (blocked components dropped, the rest scaled)."""
    step = free_step(theta, step)
    return step * step_into_limits(theta, step).unsqueeze(-1)


def _capped(step: torch.Tensor, cap: torch.Tensor) -> torch.Tensor:
    """step [.., 6] scaled (direction kept) so no joint changes more than cap [6] (unit)."""
    return step * (cap / step.abs().clamp_min(1e-12)).amin(dim=-1, keepdim=True).clamp(max=1.0)


def _rank3(M: torch.Tensor, rtol: float = 1e-6):
    """One SVD of M [.., a, b] truncated to rank 3 as `position_pinv` does: -> (pinv3(M) [.., b, a],
    M's rank-3 part [.., a, b], the projectors onto its column space [.., a, a] and row space
    [.., b, b], the largest singular values [.., 3])."""
    U, sv, Vh = torch.linalg.svd(M, full_matrices=False)
    keep = ((torch.arange(sv.shape[-1], device=M.device) < 3) & (sv > rtol * sv[..., :1])).to(M.dtype)
    inv = keep / sv.clamp_min(torch.finfo(M.dtype).tiny)
    V = Vh.transpose(-1, -2)
    Uk, Vk = U * keep.unsqueeze(-2), V * keep.unsqueeze(-2)
    pinv = V @ (inv.unsqueeze(-1) * U.transpose(-1, -2))
    part = U @ ((sv * keep).unsqueeze(-1) * Vh)
    return pinv, part, Uk @ Uk.transpose(-1, -2), Vk @ Vk.transpose(-1, -2), sv[..., :3]


def _newton_step(J: torch.Tensor, theta: torch.Tensor, du: torch.Tensor, margin: float, pinv: Optional[torch.Tensor] = None):
    """The joint step for an image error du with J [.., 4, 6], weighted away from the limits
    (joint-limit weighted least norm, after Chan & Dubey 1995): a joint within `margin` of a limit
    and heading for it has its column of J scaled by its distance to the limit / margin (0 on the
    limit: taken out), so the others make up for it. pinv: pinv3(J) if known.
    -> (step [.., 6], A [.., 6, 4], J used)."""
    step = mat_vec(position_pinv(J) if pinv is None else pinv, du)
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


def sensor_sigma_px(plant, noise_px: float) -> float:
    """The error of one look, px per image coordinate: noise_px, or (noise_px < 0) the plant's own
    centroid noise with whole-pixel rounding (a uniform error of 1/12 px^2) added."""
    if noise_px >= 0:
        return float(noise_px)
    noise = getattr(plant, "noise", None)
    std = float(getattr(noise, "std_px", 0.0) or 0.0)
    return math.sqrt(std ** 2 + (1 / 12 if getattr(noise, "round_px", False) else 0.0))


PREDICT_NEAR, PREDICT_GAIN = 0.3, 0.2  # predict_paths: an answer this near (normalised) corrects the prediction at this gain
START_REASONS = ("the criterion's choice: its predicted path stays clear",
                 "the criterion's choice would reach a joint limit",
                 "the criterion's choice would near a singular configuration",
                 "the criterion's choice leaves the network's answers",
                 "no candidate's predicted path is clear: the best conditioned one")


@torch.no_grad()
def predict_paths(learner, u_all: torch.Tensor, start: torch.Tensor, closed: bool, opt: "TrackOptions",
                  pull_max: torch.Tensor, step_max: torch.Tensor, back_max: torch.Tensor, trace: Optional[list] = None):
    """The joint path each start candidate would follow, predicted by the learnt model alone (no
    robot move): the tracking move of `_track_loop` from each coarse output start [S, C, 6] of the
    first target, where the arm's image is what the network's nearest answer theta^k(u_p) and its
    Jacobian say, v(theta) ~ u_p + pinv(A^k) (theta - theta^k(u_p)) (Eq. (23) read forwards).
    -> (room [S, C]: the least distance to a joint limit along the path (normalised); cond [S, C]:
    the worst condition number sigma_1 / sigma_3 of the predicted image Jacobian; lost [S, C]: the
    path left every answer of a winner by more than branch_radius x K)."""
    S, C, n = start.shape
    eye = torch.eye(n, device=start.device, dtype=start.dtype)
    K = float(getattr(learner, "K", 1.0))
    cur = start
    home = start.clamp(-1 + opt.margin, 1 - opt.margin)
    room = (1 - cur.abs()).amin(-1)
    cond = torch.zeros_like(room)
    lost = torch.zeros_like(room, dtype=torch.bool)
    # every `predict_stride`-th point (the caps scaled with it): a prediction, not a plan
    k = max(1, int(opt.predict_stride))
    order = list(range(k, u_all.shape[0], k)) + ([0] if closed else [u_all.shape[0] - 1] if (u_all.shape[0] - 1) % k else [])
    pull_max, step_max, back_max = pull_max * k, step_max * k, back_max * k
    for prev, p in zip([0] + order[:-1], order):
        th, A, mask, _ = branch_candidates(learner, u_all[p].expand(S, 1, -1))
        d = torch.cdist(cur, th[:, 0]).masked_fill(~mask[:, 0].unsqueeze(1), float("inf"))  # [S, C, Cw]
        d_min, k = d.min(dim=-1)
        ans = torch.gather(th[:, 0], 1, k.unsqueeze(-1).expand(S, C, n))  # [S, C, 6]
        Ak = torch.gather(A[:, 0], 1, k[..., None, None].expand(S, C, n, A.shape[-1]))  # [S, C, 6, 4]
        # one SVD of A: J = pinv3(A) [S, C, 4, 6] (du/dtheta), pinv3(J) = A's rank-3 part, and
        # J's null space (self-motion) = the complement of A's column space
        J, A3, P_col, _, sv = _rank3(Ak)
        # the path's own step, and a share of the way onto the answer where one is near (the
        # answer's linearisation holds there): the prediction does not drift off the path
        near = (d_min < PREDICT_NEAR).unsqueeze(-1)
        du = u_all[p] - u_all[prev] + PREDICT_GAIN * near * mat_vec(J, ans - cur)
        step, _, _ = _newton_step(J, cur, du, opt.margin, A3)
        N = eye - P_col
        pull = _capped(opt.pull * mat_vec(N, home - cur), pull_max)
        back = _capped(mat_vec(N, cur.clamp(-1 + opt.margin, 1 - opt.margin) - cur), back_max)
        cur = cur + _limited(cur, _capped(step + pull + back, step_max))
        if trace is not None:  # (the predicted configurations [S, C, 6], point by point)
            trace.append(cur)
        room = torch.minimum(room, (1 - cur.abs()).amin(-1))
        cond = torch.maximum(cond, sv[..., 0] / sv[..., 2].clamp_min(1e-12))  # J's sigma_1 / sigma_3 = A's
        lost = lost | (d_min > opt.branch_radius * K)
    return room, cond, lost


def start_choice(c: Candidates, crit, room, cond, lost, opt: "TrackOptions"):
    """The start branch [B, 1] among the candidates c (mask [B, 1, C]) whose predicted path keeps
    `start_room_min` from every limit, stays within `start_cond_ratio` x the best worst-condition
    number and never leaves the network's answers; none such: the best conditioned one. The
    criterion chooses among those. -> (beta [B, 1], reason [B, 1] (START_REASONS index), viable
    [B, 1, C])."""
    mask = c.mask
    inf = torch.full_like(cond, float("inf"))
    best_cond = torch.where(mask, cond, inf).amin(-1, keepdim=True)
    limit_ok = room >= opt.start_room_min
    cond_ok = cond <= opt.start_cond_ratio * best_cond
    viable = mask & limit_ok & cond_ok & ~lost
    # none clear: the best conditioned path that stays among the answers (the condition number
    # predicts a path the arm can follow better than the room does: results/tracking_tables.md)
    kept = torch.where((mask & ~lost).any(-1, keepdim=True), mask & ~lost, mask)
    best_kept = kept & (cond <= torch.where(kept, cond, inf).amin(-1, keepdim=True))
    some = viable.any(-1, keepdim=True)
    allowed = torch.where(some, viable, best_kept)
    first = choose(c, crit)  # the criterion alone
    beta = choose(Candidates(c.theta_centre, c.theta0, c.A, allowed, c.cond, c.theta_current), crit)
    pick = lambda m: torch.gather(m, -1, first.unsqueeze(-1)).squeeze(-1)
    reason = torch.where(pick(viable), 0, torch.where(~pick(limit_ok), 1, torch.where(~pick(cond_ok), 2, 3)))
    reason = torch.where(some.squeeze(-1), reason, 4)
    return beta, reason, viable


def _look(uplant, cmd, J, theta, v_hat, gain: float):
    """Move to cmd and look: -> (v seen [.., 4], x [.., 3] m, the estimate of where the arm is
    seen). Exact sensor (gain 1): the look itself. Noisy: the estimate moves with the commanded
    joints by J (cmd - theta), then takes `gain` of the look's innovation (a fixed-gain filter:
    the arm goes where it is commanded, the sensor errs). An unseen look (a plant that counts
    them: _Sight) is the prediction v_hat + J (cmd - theta): no innovation, nothing learnt."""
    count = getattr(uplant, "unseen_looks", None)
    n0 = None if count is None else count.clone()
    v, x = uplant.observe(cmd)
    pred = v_hat + mat_vec(J, cmd - theta)
    if n0 is not None:
        v = torch.where((uplant.unseen_looks > n0).unsqueeze(-1), pred, v)
    if gain >= 1:
        return v, x, v
    return v, x, pred + gain * (v - pred)


class _Secant:
    """Broyden's update of the path's J [B, 1, 4, 6]. Exact sensor: from every move (soft gate
    `secant_min`, as Broyden always did). Noisy: from the displacement since an anchor once it is
    `base_px` long (px, 4-D), and only where its innovation ||dv - J dtheta|| exceeds `reject_px`
    (smaller ones are the sensor's error, not J's), at `rate`; the anchor then moves on."""

    def __init__(self, noisy: bool, soft: float, base_px: float, reject_px: float, rate: float, u_half):
        self.noisy, self.soft, self.base, self.reject, self.rate, self.u_half = noisy, soft, base_px, reject_px, rate, u_half
        self.theta = self.v = None

    def reset(self, theta, v, where=None):
        if self.theta is None or where is None:
            self.theta, self.v = theta, v
        else:
            self.theta, self.v = torch.where(where, theta, self.theta), torch.where(where, v, self.v)

    def __call__(self, J, theta_old, v_old, theta, v):
        if not self.noisy:
            return broyden_forward(J, theta - theta_old, v - v_old, self.soft)
        dth, dv = theta - self.theta, v - self.v
        long = ((mat_vec(J, dth)) * self.u_half).norm(dim=-1, keepdim=True) >= self.base  # [B, 1, 1]
        innov = ((dv - mat_vec(J, dth)) * self.u_half).norm(dim=-1, keepdim=True)
        use = (long & (innov > self.reject)).unsqueeze(-1)
        J_new = J + self.rate * (broyden_forward(J, dth, dv) - J)
        self.reset(theta, v, long)
        return torch.where(use, J_new, J)


def _track_loop(net, learner, uplant, u_all, u_px, x_ref, crit, theta, fine_steps, online, opt, u_half, closed=False,
                sight=None):
    norm = uplant.norm
    B, n = theta.shape[0], theta.shape[-1]
    S = learner.n_seeds
    dev, dt = theta.device, theta.dtype
    eye = torch.eye(n, device=dev, dtype=dt)
    pull_max = (opt.pull_max_rad / norm.theta_half.to(device=dev, dtype=dt))  # [6] unit
    step_max = (opt.step_max_rad / norm.theta_half.to(device=dev, dtype=dt))  # [6] unit
    back_max = (opt.back_max_rad / norm.theta_half.to(device=dev, dtype=dt))  # [6] unit
    eta_a = float(net.schedules.pairs["eta_a"][1]) if online else 0.0
    K = float(getattr(net, "K", 1.0))
    sigma = sensor_sigma_px(uplant.plant, opt.noise_px)  # px per coordinate
    noisy = sigma > 0
    noise4 = 2 * sigma  # px: the mean 4-D norm of one look's error (~ 2 sigma)
    gain = opt.filter_gain if noisy else 1.0
    probe_step = opt.noisy_probe_step if noisy else getattr(net, "probe_step", 0.01)
    probe_blend = opt.noisy_probe_blend if noisy else 1.0
    u_half_d = u_half.to(device=dev, dtype=dt)
    secant = _Secant(noisy, opt.secant_min, opt.secant_snr * noise4, opt.reject_snr * math.sqrt(2) * noise4,
                     opt.noisy_secant_rate, u_half_d)
    sight = sight or _Sight(None, B, dev)

    def probe(th, vh, J_old):  # J measured by joint probes; where a probe's look was unseen, J_old kept
        n0 = sight.count()
        J_new = probe_jacobian(uplant, th, vh, probe_step, central=noisy)
        return torch.where((sight.count() > n0)[..., None, None], J_old, J_new)

    probe_moves = 2 * n if noisy else n
    v, x = uplant.observe(theta)
    parts, coarse, branch_d, recover, px_true, unseen = [], [], [], [], [], []
    start_info = {}
    for p in range(u_all.shape[0]):
        u = u_all[p].expand(B, 1, -1)
        n_point = sight.count()
        if p == 0:  # onto the path, in a branch the learnt model predicts can follow the whole path
            th_all, A_all, mask, _ = branch_candidates(net, u)
            cond_now = condition_number(A_all)
            c = Candidates(th_all, th_all, A_all, mask, cond_now, theta)  # the criterion judges these answers
            if opt.start == "predict":
                th_s, _, mask_s, _ = branch_candidates(learner, u_all[0].expand(S, 1, -1))
                room, cond_p, lost = predict_paths(learner, u_all, th_s[:, 0], closed, opt, pull_max, step_max, back_max)
                rep = lambda t: t.unsqueeze(1).repeat(B // S, 1, 1)  # [S, C] -> [B, 1, C] criterion-major
                beta, reason, viable = start_choice(c, crit, rep(room), rep(cond_p), rep(lost), opt)
                start_info = {"candidate": beta[:, 0], "reason": reason[:, 0], "n_candidates": mask.sum(-1)[:, 0],
                              "n_viable": viable.sum(-1)[:, 0], "first_choice": choose(c, crit)[:, 0],
                              "room": _pick(rep(room).unsqueeze(-1), beta)[:, 0, 0],
                              "cond": _pick(rep(cond_p).unsqueeze(-1), beta)[:, 0, 0]}
            else:
                viable = mask
                if opt.start == "chain":
                    worst, closes = rehearse(net, u_all, th_all[:, 0], mask[:, 0], closed)  # [B, C]
                    viable = start_branch(worst, closes, mask[:, 0], opt.rehearse_jump).unsqueeze(1)
                beta = choose(Candidates(th_all, th_all, A_all, viable, cond_now, theta), crit)  # [B, 1]
            theta0 = _pick(th_all, beta)
            cmd, outside = uplant.command(theta0)
            n0 = sight.count()
            v, x = uplant.observe(cmd)
            v = torch.where((sight.count() > n0).unsqueeze(-1), u, v)  # unseen: where the coarse move aimed
            theta, v_hat = cmd, v
            J_net = position_pinv(_pick(A_all, beta))
            J = probe(theta, v, J_net) if opt.probe_start else J_net
            moves0 = 1 + (probe_moves if opt.probe_start else 0)
            thetas, vs, xs, outs = [theta], [v], [x], [outside]
            secant.reset(theta, v)
            n_settle = max(opt.start_fine_steps, fine_steps)
            moves0 = torch.full((B, 1), float(moves0), device=dev, dtype=dt)
            active = torch.ones(B, 1, dtype=torch.bool, device=dev)
            for i in range(2 * n_settle):
                if i == n_settle:  # still off the path: J measured again where the arm is, then as many moves more
                    active = ((u - v_hat) * u_half).norm(dim=-1) > opt.far_px
                    if not bool(active.any()):
                        break
                    J = torch.where(active[..., None, None], probe(theta, v_hat, J), J)
                    moves0 = moves0 + active * float(probe_moves)
                # Newton, and all the way back inside `margin` in J's null space: the first point's
                # configuration is where the potential keeps it, so a closed path closes on it
                J_pinv, _, _, P_row, _ = _rank3(J)
                step, _, _ = _newton_step(J, theta, u - v_hat, opt.margin, J_pinv)
                step = step + mat_vec(eye - P_row, theta.clamp(-1 + opt.margin, 1 - opt.margin) - theta)
                cmd, outside = uplant.command(theta + _limited(theta, step) * active.unsqueeze(-1))
                v_new, x_new, vh_new = _look(uplant, cmd, J, theta, v_hat, gain)
                J = secant(J, theta, v, cmd, v_new)
                a3 = active.unsqueeze(-1)
                theta, v, x, v_hat = cmd, torch.where(a3, v_new, v), torch.where(a3, x_new, x), torch.where(a3, vh_new, v_hat)
                thetas.append(theta), vs.append(v), xs.append(x), outs.append(outside)
                moves0 = moves0 + active
            keep = fine_steps + 1
            result = ReachResult(torch.stack(thetas[-keep:]), torch.stack(vs[-keep:]), torch.stack(xs[-keep:]),
                                 torch.stack(outs[-keep:]), moves0)
            parts.append(reach_errors(result, x_ref[:1], u_px[:1], u_half))
            coarse.append(torch.ones(B, 1, dtype=torch.bool, device=dev))
            recover.append(torch.zeros(B, 1, dtype=torch.bool, device=dev))
            branch_d.append(torch.zeros(B, 1, device=dev, dtype=dt))
            px_true.append(_true_px(uplant, x, u_px[:1]))
            unseen.append(sight.count() > n_point)
            home = theta
            continue
        moves = torch.zeros(B, 1, device=dev, dtype=dt)
        miss = ((u - v_hat) * u_half).norm(dim=-1) > opt.far_px  # [B, 1]: the arm is off the path
        reprobe = opt.jacobian == "probe" or (opt.probe_every > 0 and p % opt.probe_every == 0)
        if opt.jacobian == "network":  # the network's A of the sub-cluster the arm is in
            mu, j = _branch_slot(net, u, theta)
            J = position_pinv(_pick(branch_candidates(net, u)[1], j))
        if reprobe:  # J measured where the arm is: one small move of each joint (n extra moves; 2n noisy)
            J = J + probe_blend * (probe(theta, v_hat, J) - J)
            moves = moves + probe_moves
        if bool(miss.any()):  # servo back in the same branch (one host sync a point: a controller's decision)
            theta, v, x, v_hat, J, m, miss = _recover(uplant, theta, v, x, v_hat, J, u, miss, opt, step_max, gain,
                                                       secant, probe, probe_moves, u_half)
            moves = moves + m
        jump = miss & opt.branch_change  # still off after the servo, and allowed: a fresh coarse move
        th_crit, A_crit = net.query(u, crit, theta) if opt.branch_change else (theta, None)
        J_pinv, _, _, P_row, _ = _rank3(J)
        step, A, Jw = _newton_step(J, theta, u - v_hat, opt.margin, J_pinv)  # [B, 1, 6], [B, 1, 6, 4]
        N = eye - P_row  # J's null space: self-motion
        # the pull's target: the configuration the path started in (reference=start, a fixed
        # potential: the configuration is a function of the position and closed paths close) or
        # the branch's coarse output (reference=network), kept `margin` inside the limits; and,
        # uncapped by pull_max, the way back inside the margin for a joint outside it
        if opt.reference == "start":
            if opt.follow_rate > 0:
                ref = _branch_answer(net, u, theta)
                home = home + opt.follow_rate * (ref - home)
            ref = home
        else:
            ref = _branch_answer(net, u, theta)
        ref = ref.clamp(-1 + opt.margin, 1 - opt.margin)
        pull = _capped(opt.pull * mat_vec(N, ref - theta), pull_max)
        back = _capped(mat_vec(N, theta.clamp(-1 + opt.margin, 1 - opt.margin) - theta), back_max)
        step = _limited(theta, _capped(step + pull + back, step_max))
        target = torch.where(jump.unsqueeze(-1), th_crit, theta + step)
        if opt.branch_change:
            home = torch.where(jump.unsqueeze(-1), th_crit, home)
        cmd, outside = uplant.command(target)
        v_new, x_new, vh_new = _look(uplant, cmd, J, theta, v_hat, gain)
        if opt.branch_change:
            vh_new = torch.where(jump.unsqueeze(-1), v_new, vh_new)
        J_new = secant(J, theta, v, cmd, v_new)
        J = torch.where(jump[..., None, None], position_pinv(A_crit), J_new) if opt.branch_change else J_new
        theta, v, x, v_hat = cmd, v_new, x_new, vh_new
        thetas, vs, xs, outs = [theta], [v], [x], [outside]
        for k in range(fine_steps):
            step, _, _ = _newton_step(J, theta, u - v_hat, opt.margin)
            cmd, outside = uplant.command(theta + _limited(theta, _capped(step, step_max)))
            n0 = sight.count()
            v_new, x_new, vh_new = _look(uplant, cmd, J, theta, v_hat, gain)
            dtheta, dv = cmd - theta, v_new - v
            J = secant(J, theta, v, cmd, v_new)
            if online and k == 0:  # Eq. (26) on the sub-cluster the arm is in, as the paper learns online
                mu, j = _branch_slot(net, u, theta)
                rate = eta_a if not noisy else eta_a * _snr_gate(dv, u_half, noise4)
                if sight.on:  # nothing learnt from an unseen look
                    rate = rate * (sight.count() == n0).to(dt)
                online_update(net, mu, j, dtheta, dv, rate)
            theta, v, x, v_hat = cmd, v_new, x_new, vh_new
            thetas.append(theta), vs.append(v), xs.append(x), outs.append(outside)
        moves = moves + 1.0 + fine_steps
        result = ReachResult(torch.stack(thetas), torch.stack(vs), torch.stack(xs), torch.stack(outs), moves)
        parts.append(reach_errors(result, x_ref[p:p + 1], u_px[p:p + 1], u_half))
        coarse.append(jump)
        recover.append(miss | (moves > 1.0 + fine_steps + (probe_moves if reprobe else 0)))
        branch_d.append(mat_vec(N, ref - theta).norm(dim=-1))
        px_true.append(_true_px(uplant, x, u_px[p:p + 1]))
        unseen.append(sight.count() > n_point)
    extra = {"coarse": torch.cat(coarse, dim=1), "branch_distance": torch.cat(branch_d, dim=1),
             "recovered": torch.cat(recover, dim=1), "pixel_true": torch.cat(px_true, dim=1), "start": start_info,
             "unseen": torch.cat(unseen, dim=1)}
    return parts, extra


def _true_px(uplant, x, u_px):
    """Where the arm really is in the plant's images against the target, noise-free: [B, 1] px."""
    return (uplant.plant.project(x) - u_px).norm(dim=-1)


def _snr_gate(dv, u_half, noise4: float):
    """Online learning on a noisy sensor: a fine move's weight ||dv||^2 / (||dv||^2 + (10 noise)^2)
    (a move the sensor's error dominates teaches A mostly noise): [B, 1]."""
    d2 = (dv * u_half).norm(dim=-1).square()
    return d2 / (d2 + (10 * noise4) ** 2)


def _branch_answer(net, u, theta):
    """The winner's coarse output nearest the arm's configuration theta [B, 1, 6] (its branch)."""
    th_br, _, mask, _ = branch_candidates(net, u)
    d = (th_br - theta.unsqueeze(-2)).norm(dim=-1).masked_fill(~mask, float("inf"))
    return _pick(th_br, d.argmin(dim=-1))


def _branch_slot(net, u, theta):
    """(winner mu [B, 1], its sub-cluster j [B, 1] nearest theta): the one the arm is in."""
    th_br, _, mask, mu = branch_candidates(net, u)
    d = (th_br - theta.unsqueeze(-2)).norm(dim=-1).masked_fill(~mask, float("inf"))
    return mu, d.argmin(dim=-1)


def _recover(uplant, theta, v, x, v_hat, J, u, miss, opt, step_max, gain, secant, probe, probe_moves, u_half):
    """A point the arm missed (miss [B, 1]) is servoed back to in the same branch: J measured
    where the arm is (probes), then up to `recover_steps` trust-region Newton moves (each capped
    at step_max per joint, limit-weighted), only where still missed (a masked arm does not move).
    -> (theta, v, x, v_hat, J, robot moves [B, 1], still missed [B, 1])."""
    m4 = miss[..., None, None]
    J = torch.where(m4, probe(theta, v_hat, J), J)
    moves = miss * float(probe_moves)
    for _ in range(opt.recover_steps):
        step, _, _ = _newton_step(J, theta, u - v_hat, opt.margin)
        cmd, _ = uplant.command(theta + _limited(theta, _capped(step, step_max)))
        cmd = torch.where(miss.unsqueeze(-1), cmd, theta)
        v_new, x_new, vh_new = _look(uplant, cmd, J, theta, v_hat, gain)
        keep = miss.unsqueeze(-1)
        if not secant.noisy:  # (noisy: the probes just measured J; a short move teaches it noise)
            J = torch.where(m4, secant(J, theta, v, cmd, v_new), J)
        theta = cmd
        v, x, v_hat = torch.where(keep, v_new, v), torch.where(keep, x_new, x), torch.where(keep, vh_new, v_hat)
        moves = moves + miss
        miss = miss & (((u - v_hat) * u_half).norm(dim=-1) > opt.far_px)
    return theta, v, x, v_hat, J, moves, miss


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
    theta [S, P, 6] rad (P = laps x points per lap); points_one_lap [P1, 3] m. With
    extra["unseen"] [S, P] (a plant that can fail to see): the errors are those of the points
    no seed had an unseen look at, and "occlusion" gives the shares (the joint metrics use every
    point: the arm went there)."""
    unseen = extra.get("unseen")
    keep = None
    if unseen is not None:
        errors, keep = seen_points(errors, unseen)
        if keep.numel() == 0:
            raise DataError(f"every one of the path's {unseen.shape[1]} points had a look whose LED was not seen "
                            "(for some seed): no figure to give")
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
    r["coarse_moves"] = int(extra["coarse"][:, 1:].sum())  # after the first point (whose move is coarse)
    if "recovered" in extra:
        r["recovered_points"] = int(extra["recovered"].sum())
    if "pixel_true" in extra:  # where the arm really is in the images, without the sensor's error
        r["pixel_true"] = summarise(extra["pixel_true"] if keep is None else extra["pixel_true"][:, keep])
    if unseen is not None:
        r["occlusion"] = {"points_dropped_share": 1.0 - keep.numel() / unseen.shape[1], "points_kept": int(keep.numel()),
                          "seed_points_unseen_share": float(unseen.to(torch.float64).mean())}
    st = extra.get("start") or {}
    if st:
        r["start_branch"] = {"candidate_per_seed": [int(v) for v in st["candidate"]],
                             "criterion_first_choice_per_seed": [int(v) for v in st["first_choice"]],
                             "candidates_per_seed": [int(v) for v in st["n_candidates"]],
                             "viable_per_seed": [int(v) for v in st["n_viable"]],
                             "reason_per_seed": [START_REASONS[int(v)] for v in st["reason"]],
                             "predicted_room_per_seed": [round(float(v), 4) for v in st["room"]],
                             "predicted_cond_per_seed": [round(float(v), 2) for v in st["cond"]],
                             "seeds_off_criterion_choice": int((st["candidate"] != st["first_choice"]).sum())}
    return r
