"""The standard SOM visual-motor controller (paper §3; Martinetz/Ritter/Schulten, Walter/Schulten).

Each neuron gamma holds (w_gamma [4], theta_gamma [6], A_gamma [6, 4]); the output is the
neighbourhood-weighted average of the neurons' linear maps, Eqs. (7)-(8); learning follows
Eqs. (9)-(15). Every quantity is in the normalised units of §5.1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional

import torch

from ..criteria import Criterion
from ..errors import ConfigError
from ..linalg import mat_vec, solve_spd_right
from .base import Explores, Learner, SOMOptions, UnitPlant, check_explore, per_seed, secant_gain, uniform



# A neighbourhood weight below H_MIN changes no float32 parameter (its ulp is ~1e-7 relative): a
# step sets it to 0 and reads and updates only the neurons the winner reaches with h >= H_MIN
# (Eqs. 7, 11-15); far neighbours would otherwise carry denormal h (exp(-d^2 / 2 sigma^2) < 1e-38)
H_MIN = 1e-16
WINDOW_CHUNK = 1000  # steps between window choices (a host-side check)
THETA_INITS = ("centre", "uniform")


@dataclass
class KSOMOptions(SOMOptions):
    """Table III's (eta_w, eta_t, eta_a, sigma) = (0.1, 0.2, 0.9, 0.1), read as final values of
    Eq. (16), except sigma (its final 1.0: results/ablations.md)."""

    eta_t: List[float] = field(default_factory=lambda: [1.0, 0.2])  # Eq. (14)
    # Eq. (16): a final spread of 1.0 keeps neighbours coupled, so neurons trapped at a joint corner recover
    sigma: List[float] = field(default_factory=lambda: [3.0, 1.0])
    # §3's hard limiter on every command (without it theta_gamma drifts along the arm's self-motion)
    limiter: bool = True
    theta_init: str = "centre"  # Eqs. (5), (7): initial theta_gamma at the range centre | uniform U(-1, 1)
    theta_limit: bool = False  # Eq. (14) followed by clamping theta_gamma to the joint limits
    # Eq. (8) in training plus a Gaussian joint perturbation of this std (normalised), as sc's Eq. (24),
    # so Eq. (12) sees every joint direction and corrects A's self-motion part
    explore: float = 0.05
    # both training moves are clamped to +-(1 - train_margin) (test-time commands to +-1), so the
    # answers' overshoot stays inside the real limits; limiter=false: no clamp at all
    train_margin: float = 0.1
    # Eqs. (11)-(12) with each neuron's own prediction error in the brackets (local linear maps)
    # instead of the neighbourhood's blended one, so a theta map folded across branches closes;
    # use with theta_limit
    own_error: bool = False
    # with own_error: Eq. (11)'s bracket minus k (I - A_gamma A_gamma^+) theta_gamma, a pull towards the
    # range centre along the arm's self-motion (gradient projection, Liegeois 1977; not in §3)
    self_motion_pull: float = 0.0

    def check(self) -> None:
        super().check()
        check_explore(self.explore)
        if not (math.isfinite(self.self_motion_pull) and self.self_motion_pull >= 0):
            raise ConfigError(f"model.self_motion_pull must be a finite value >= 0, got {self.self_motion_pull}")
        if self.self_motion_pull > 0 and not self.own_error:
            raise ConfigError(f"model.self_motion_pull={self.self_motion_pull} needs model.own_error=true "
                              "(it pulls each neuron's own theta)")
        if not (math.isfinite(self.train_margin) and 0 <= self.train_margin < 1):
            raise ConfigError(f"model.train_margin must be in [0, 1) (normalised joint units), got {self.train_margin}")
        if self.theta_init not in THETA_INITS:
            raise ConfigError(f"model.theta_init {self.theta_init!r} not supported. Available: {', '.join(THETA_INITS)}")


SELF_MOTION_RIDGE = 1e-4  # (A^T A + ridge I): a neuron whose A has collapsed keeps a finite projection


def self_motion(A: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """(I - A A^+) theta [..., 6] for A [..., 6, 4], A^+ = (A^T A + ridge I)^-1 A^T: the part of
    theta that the image moves A maps cannot reach (the self-motion when A = J^+). The 4 x 4 solve
    is the step's shared SPD solve (no host-side check; written out when compiled)."""
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    coeff = solve_spd_right(A.transpose(-1, -2) @ A + SELF_MOTION_RIDGE * eye, theta.unsqueeze(-2) @ A)  # [..., 1, 4]
    return theta - (coeff @ A.transpose(-1, -2)).squeeze(-2)


class KSOM(Explores, Learner):
    """State: w [S, L, 4], theta [S, L, 6], A [S, L, 6, 4] (normalised units)."""

    name = "ksom"
    Options = KSOMOptions
    REMOVED_OPTIONS = {"a_decay": 0.0, "fine_secant": False}  # measured, not kept (base.Learner)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.window: Optional[torch.Tensor] = None  # lattice offsets [W, 3] a step reaches; None: all

    def state_shapes(self):
        S, L, n = self.n_seeds, self.lattice.size, self.n_joints
        return {"w": (S, L, 4), "theta": (S, L, n), "A": (S, L, n, 4)}

    def init_state(self, generators: List[torch.Generator]) -> None:
        """Random initial conditions, one generator per seed: w ~ U(-1, 1), A ~ U(-a, a), theta at
        the centre of the joint ranges (theta_init="uniform": U(-1, 1)); the paper only says
        "random initialisation" (§5.3.1). The draws are the same either way (theta is drawn, then
        zeroed), so w and A do not depend on theta_init."""
        L, n, a, dev, dt = self.lattice.size, self.n_joints, self.a_init_scale, self.device, self.dtype
        self.state = {
            "w": per_seed(lambda g: uniform((L, 4), g, -1, 1, dev, dt), generators),
            "theta": per_seed(lambda g: uniform((L, n), g, -1, 1, dev, dt), generators),
            "A": per_seed(lambda g: uniform((L, n, 4), g, -a, a, dev, dt), generators),
        }
        if self.theta_init == "centre":
            # Eqs. (5), (7): every theta_gamma starts at the centre of the joint ranges (0 in
            # normalised units), as Fig. 5's collected clusters suggest
            self.state["theta"].zero_()

    def blend(self, h: torch.Tensor, w=None, theta=None, A=None):
        """Neighbourhood averages for h [S, T, L]: (sum h (theta - A w) / s [S, T, 6], sum h A / s [S, T, 6, 4]).
        w, theta, A default to the whole state; a step passes the neurons of its window instead."""
        w = self.state["w"] if w is None else w
        theta = self.state["theta"] if theta is None else theta
        A = self.state["A"] if A is None else A
        S, L, n = theta.shape
        T = h.shape[1]
        s = h.sum(-1, keepdim=True)  # [S, T, 1]
        if T <= 4:  # training: sum_l h_l A_l w_l as one bmm over (l), not S*L tiny matmuls
            hw = (h.unsqueeze(-1) * w.unsqueeze(1)).permute(0, 2, 1, 3).reshape(S, L, T * 4)
            M = torch.bmm(A.reshape(S, L, n * 4).transpose(1, 2), hw).view(S, n, 4, T, 4)
            hAw = M.diagonal(dim1=2, dim2=4).sum(-1).transpose(1, 2)  # [S, T, 6]
        else:
            hAw = torch.bmm(h, mat_vec(A, w))
        b = (torch.bmm(h, theta) - hAw) / s  # [S, T, 6]
        A_bar = (torch.bmm(h, A.reshape(S, L, n * 4)) / s).reshape(S, T, n, 4)  # [S, T, 6, 4]
        return b, A_bar

    def prepare_chunk(self, t: int, remaining: int) -> int:
        """Pick the neighbourhood window for the next chunk of steps: the neurons a winner reaches
        with h >= H_MIN at the chunk's widest sigma, or the whole lattice while that is most of it."""
        n = min(remaining, WINDOW_CHUNK)
        sigma = max(float(self.schedules.law(*self.schedules.pairs["sigma"], float(t + k), self.schedules.t_max))
                    for k in (0, n))  # the laws are monotone: the widest sigma is at an end
        offsets = self.lattice.window(sigma, H_MIN)
        self.window = offsets if 2 * offsets.shape[0] < self.lattice.size else None
        return n

    def shape_key(self):
        return (super().shape_key(), None if self.window is None else tuple(self.window.shape))

    def _gather(self, key: str, index: Optional[torch.Tensor]) -> torch.Tensor:
        return self.state[key] if index is None else self.state[key][self.seeds.unsqueeze(-1), index]

    def _add(self, key: str, index: Optional[torch.Tensor], coeff: torch.Tensor, change: torch.Tensor) -> None:
        """state[key][s, index] += coeff * change (index None: every neuron); masked slots carry coeff 0."""
        if index is None:
            self.state[key] = torch.addcmul(self.state[key], coeff, change)
            return
        S, L = self.state[key].shape[:2]
        flat = self.state[key].view(S * L, *self.state[key].shape[2:])
        flat.index_add_(0, (index + L * self.seeds.unsqueeze(-1)).reshape(-1),
                        (coeff * change).reshape(-1, *flat.shape[1:]))

    def step(self, t, u_t, theta_t, plant: UnitPlant, **streams) -> Dict[str, torch.Tensor]:
        """One sample per seed: u_t [S, 4] (theta_t is not used: the SOM learns from its own moves);
        streams["explore"] [S, 6], if given, is added to the fine move (Eq. 8).
        Only the neurons of the current window (all of them early on) are read and updated."""
        lr = self.schedules.values(t)
        mu = self.winner(u_t.unsqueeze(1))[:, 0]  # Eq. (6), [S]
        if self.window is None:
            index = None
            h = self.lattice.neighbourhood(mu, lr["sigma"])  # [S, L], h_gamma of Eq. (7)
        else:
            index, inside, d2 = self.lattice.neighbours(mu, self.window)  # [S, W]
            h = torch.exp(-d2 / (2 * lr["sigma"].square())) * inside  # the same h, on the window
        h = h * (h >= H_MIN)  # both ways the same neurons learn, and no denormal h slows the step
        w, theta, A = (self._gather(k, index) for k in ("w", "theta", "A"))
        b, A_bar = self.blend(h.unsqueeze(1), w, theta, A)
        b, A_bar = b[:, 0], A_bar[:, 0]  # [S, 6], [S, 6, 4]
        explore = streams.get("explore", 0.0)  # [S, 6]: this step's perturbation of the fine move
        bound = 1.0 - self.train_margin  # the training limiter, inside the range (none with limiter=false)
        inner = (lambda th: th.clamp(-bound, bound)) if plant.limiter and self.train_margin > 0 else (lambda th: th)
        theta0, _ = plant.command(inner(b + mat_vec(A_bar, u_t)))  # Eq. (7), coarse
        v0, _ = plant.observe(theta0)
        theta1, _ = plant.command(inner(theta0 + mat_vec(A_bar, u_t - v0) + explore))  # Eq. (8), fine, explored
        v1, x1 = plant.observe(theta1)
        dv = v1 - v0  # Eq. (9)
        dtheta_out = theta1 - theta0  # Eq. (10)
        hs = (h / h.sum(-1, keepdim=True)).unsqueeze(-1)  # h_gamma / s, [S, L or W, 1]
        gain = secant_gain(dv)  # [S], 1 / ||dv||^2 guarded where ||dv||^2 is tiny
        if self.own_error:
            # Eqs. (11)-(12), each neuron's own error: Delta theta_gamma = h_gamma (theta_0 -
            # theta_gamma - A_gamma (v_0 - w_gamma)), Delta A_gamma = h_gamma (dtheta - A_gamma dv)
            # dv^T / ||dv||^2 (brackets [S, W, 6]; local linear maps, each fitted to this sample)
            e_theta = theta0.unsqueeze(1) - theta - mat_vec(A, v0.unsqueeze(1) - w)
            e_A = dtheta_out.unsqueeze(1) - mat_vec(A, dv.unsqueeze(1))
            weight = h.unsqueeze(-1)  # h_gamma, [S, L or W, 1]
            if self.self_motion_pull > 0:
                e_theta = e_theta - self.self_motion_pull * self_motion(A, theta)
        else:
            # Eq. (11): Delta theta_gamma = (h_gamma / s) e_theta; Eq. (12): Delta A_gamma =
            # (h_gamma / s) e_A dv^T / ||dv||^2; the brackets [S, 1, 6] are the same for every gamma
            e_theta = (theta0 - (b + mat_vec(A_bar, v0))).unsqueeze(1)
            e_A = (dtheta_out - mat_vec(A_bar, dv)).unsqueeze(1)
            weight = hs
        outer = e_A.unsqueeze(-1) * dv.view(-1, 1, 1, 4)  # [S, 1 or W, 6, 4]
        # Eqs. (13)-(15), all from the parameters before this step (one fused op per tensor)
        self._add("w", index, lr["eta_w"] * h.unsqueeze(-1), u_t.unsqueeze(1) - w)
        self._add("theta", index, lr["eta_t"] * weight, e_theta)
        self._add("A", index, (lr["eta_a"] * weight * gain.view(-1, 1, 1)).unsqueeze(-1), outer)
        if self.theta_limit:
            # Eq. (14) with a hard limiter: theta_gamma stays inside the joint limits (§3: the SOM
            # leaves them "unless explicitly constrained using a hard-limiter"); a theta_gamma
            # outside answers every target of its cell from a clamped corner
            self.state["theta"].clamp_(-1.0, 1.0)
        return {"v1": v1, "x1": x1, "robot_moves": torch.full_like(gain, 2.0)}  # robot moves: coarse + fine

    @torch.no_grad()
    def adapt(self, u: torch.Tensor, result, plant: UnitPlant, criterion=None, theta_current=None) -> None:
        """Online learning while solving: the standard SOM learns from its own moves, so one more
        training step (Eqs. 7-15) on each target u [S, T, 4] at the final schedule values."""
        t = torch.tensor(self.schedules.t_max, device=self.device, dtype=self.dtype)
        self.prepare_chunk(int(self.schedules.t_max), u.shape[1])
        for k in range(u.shape[1]):
            self.step(t, u[:, k], None, plant)

    def query(self, u: torch.Tensor, criterion: Criterion = "la", theta_current: Optional[torch.Tensor] = None):
        """Eqs. (6)-(7): one answer per target (the criterion does not apply: no redundancy kept)."""
        mu = self.winner(u)  # [S, T]
        sigma = self.schedules.pairs["sigma"][1]  # Eq. (7) with the final spread of Eq. (16)
        h = self.lattice.neighbourhood(mu, sigma)  # [S, T, L]
        b, A_bar = self.blend(h)
        theta0 = b + mat_vec(A_bar, u)
        return theta0, A_bar
