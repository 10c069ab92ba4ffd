"""`model=ibvs`: the model-based reference controller a roboticist would use instead of a learner.

No learning: it knows the plant's model (the nominal arm and rig it is built on, or a calibrated
rig: `camera=` at train time). The coarse move is damped-least-squares IK on the model to the
target triangulated from the two images; fine moves are Eq. (28) with the model's image
Jacobian, A = pinv(du/dtheta) at the arm's present configuration (image-based visual servoing,
as ViSP-style libraries do). Criteria where they apply: la starts the IK from the current
configuration, ma from zero with a null-space pull towards zero; mc has no counterpart (the IK
has one answer per start) and is la. Everything in the learners' normalised units.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import torch

from ..errors import ConfigError
from .base import TEST_TIME, Learner
from .reach import LimitAware, ReachPart, ReachState, position_pinv

CRITERIA = ("la", "ma", "mc")


@dataclass
class IBVSOptions:
    """The reference controller's options (no lattice, no schedules: nothing is learnt)."""

    limiter: bool = True  # hard limiter on every commanded joint vector
    ik_iters: int = field(default=100, metadata=TEST_TIME)  # damped-least-squares IK iterations (coarse move)
    damping: float = field(default=0.01, metadata=TEST_TIME)  # lambda of the DLS step (m)
    null_gain: float = field(default=0.1, metadata=TEST_TIME)  # ma: null-space pull towards zero per iteration
    triangulate_iters: int = field(default=10, metadata=TEST_TIME)  # Gauss-Newton steps from the two images
    ik_starts: int = field(default=8, metadata=TEST_TIME)  # the criterion's start, zero, and fixed spread starts
    ik_tol_mm: float = field(default=0.1, metadata=TEST_TIME)  # a start has converged within this (mm)

    def check(self) -> None:
        if self.ik_starts < 2 or not self.ik_tol_mm > 0:
            raise ConfigError(f"model.ik_starts must be >= 2 and model.ik_tol_mm > 0, got {self.ik_starts}, {self.ik_tol_mm}")
        if self.ik_iters < 1 or self.triangulate_iters < 1:
            raise ConfigError(f"model.ik_iters and model.triangulate_iters must be >= 1, got "
                              f"{self.ik_iters}, {self.triangulate_iters}")
        if not self.damping > 0:
            raise ConfigError(f"model.damping must be > 0 (m), got {self.damping}")
        if not 0 <= self.null_gain <= 1:
            raise ConfigError(f"model.null_gain must be in [0, 1], got {self.null_gain}")


class ModelJacobian(ReachPart):
    """Eq. (28) with the model's image Jacobian where the arm is now (no robot move)."""

    def __init__(self, learner: "IBVS"):
        self.learner = learner

    def before_step(self, r: ReachState) -> None:
        r.A = position_pinv(self.learner.image_jacobian(r.theta))


class IBVS(Learner):
    """State: none. `set_model(plant)` gives it the model it computes with (pipeline does)."""

    name = "ibvs"
    Options = IBVSOptions
    model_based = True  # needs set_model; trains on no data

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.model = None

    def set_model(self, plant) -> None:
        """The plant model (kinematics, rig, limits) it plans with, kept in float64."""
        self.model = plant.to(dtype=torch.float64)
        self.norm = self.model.normaliser
        g = torch.Generator().manual_seed(0)  # the same starts for every query (host draw, once)
        self.spread = (1.6 * torch.rand(self.ik_starts - 2, self.n_joints, generator=g, dtype=torch.float64)
                       - 0.8).to(self.model.device)

    def _need_model(self):
        if self.model is None:
            raise ConfigError("model=ibvs has no plant model: call set_model(plant) (pipeline.train / load do)")
        return self.model

    def state_shapes(self) -> Dict[str, tuple]:
        return {}

    def init_state(self, generators: List[torch.Generator]) -> None:
        self.state = {}

    def fit(self, *args, **kwargs) -> None:
        """Nothing to learn: zero steps, zero robot moves."""
        self.robot_moves_per_sample = torch.zeros(self.n_seeds, device=self.device, dtype=self.dtype)

    def adapt(self, *args, **kwargs) -> None:
        """Online learning: nothing to learn."""

    def reach_parts(self, own_query: bool = True) -> List:
        return [ModelJacobian(self), LimitAware()]

    # ------------------------------------------------------------------ the model, in unit coordinates
    def image_jacobian(self, theta_unit: torch.Tensor) -> torch.Tensor:
        """d u_unit / d theta_unit [..., 4, n] of the model at theta_unit [..., n]."""
        model = self._need_model()
        th = self.norm.theta_from_unit(theta_unit.to(torch.float64))
        x = model.position(th)
        J_pos = model.robot.jacobian(th) * self.norm.theta_half  # [..., 3, n] m per unit
        J_img = model.projection_jacobian(x) / self.norm.u_half.unsqueeze(-1)  # [..., 4, 3] unit per m
        return (J_img @ J_pos).to(theta_unit.dtype)

    def triangulate(self, u_unit: torch.Tensor) -> torch.Tensor:
        """The 3-D point [..., 3] m the model's two cameras see at u_unit [..., 4] (Plant.triangulate)."""
        return self._need_model().triangulate(self.norm.u_from_unit(u_unit.to(torch.float64)), self.triangulate_iters)

    def inverse_kinematics(self, x_target: torch.Tensor, theta_start: torch.Tensor, null_pull: bool) -> torch.Tensor:
        """Damped least squares on the model: theta_unit [..., n] with position(theta) near x_target
        [..., 3] m, from theta_start, inside the limits; with null_pull, each step also moves
        towards zero in the Jacobian's null space (minimum angle norm, Eq. 30's intent)."""
        model = self._need_model()
        theta = theta_start.to(torch.float64).clamp(-1, 1)
        eye3 = torch.eye(3, dtype=torch.float64, device=theta.device)
        lam2 = self.damping ** 2
        for _ in range(self.ik_iters):  # iterations of one solve, not a batch axis
            th = self.norm.theta_from_unit(theta)
            e = x_target - model.position(th)  # [..., 3] m
            J = model.robot.jacobian(th) * self.norm.theta_half  # [..., 3, n] m per unit
            JJt = J @ J.transpose(-1, -2) + lam2 * eye3
            step = (J.transpose(-1, -2) @ torch.linalg.solve(JJt, e.unsqueeze(-1))).squeeze(-1)
            if null_pull:
                J_pinv = J.transpose(-1, -2) @ torch.linalg.inv(JJt)  # [..., n, 3]
                pull = -self.null_gain * theta
                step = step + pull - (J_pinv @ (J @ pull.unsqueeze(-1))).squeeze(-1)
            theta = (theta + step).clamp(-1, 1)
        return theta

    def _spread_starts(self, lead, device) -> torch.Tensor:
        """ik_starts - 2 fixed joint configurations spread over the unit box [K, ..., n] (the same
        for every query: a deterministic generator)."""
        pts = self.spread.to(device)  # made once, in set_model
        return pts.view(-1, *([1] * len(lead)), self.n_joints).expand(-1, *lead, self.n_joints)

    # ------------------------------------------------------------------ solving
    def query(self, u: torch.Tensor, criterion="la", theta_current: Optional[torch.Tensor] = None):
        """u [S, T, 4] unit -> (theta0 [S, T, 6] the IK solution, A [S, T, 6, 4] the model's
        pseudo-inverse image Jacobian there)."""
        if callable(criterion) or criterion not in CRITERIA:
            raise ConfigError(f"model=ibvs supports the criteria {', '.join(CRITERIA)}, got {criterion!r}")
        x_t = self.triangulate(u)
        lead, n = u.shape[:-1], self.n_joints
        current = (torch.zeros(*lead, n, dtype=torch.float64, device=u.device) if theta_current is None
                   else theta_current.to(torch.float64).expand(*lead, n))
        # projected DLS stalls on a joint limit from some starts (about 5 % from a random current
        # configuration): solve from several and keep the criterion's best among those that converged
        starts = torch.cat([(current if criterion != "ma" else torch.zeros_like(current)).unsqueeze(0),
                            torch.zeros_like(current).unsqueeze(0),
                            self._spread_starts(lead, u.device)])  # [K, ..., n]
        theta = self.inverse_kinematics(x_t.unsqueeze(0), starts, null_pull=criterion == "ma")
        model = self.model
        miss = 1000 * (model.position(self.norm.theta_from_unit(theta)) - x_t).norm(dim=-1)  # [K, ...] mm
        score = (theta - current).norm(dim=-1) if criterion != "ma" else theta.norm(dim=-1)  # Eq. (29) / (30)
        score = torch.where(miss <= self.ik_tol_mm, score, 1e6 + miss)  # none converged: the closest miss
        best = score.argmin(0)  # [...]
        theta0 = torch.take_along_dim(theta, best[None, ..., None], dim=0).squeeze(0).to(u.dtype)
        return theta0, position_pinv(self.image_jacobian(theta0))
