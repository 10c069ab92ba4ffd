"""vmc_torch's own redundancy-preserving SOM (`model=sc`): §4.2-4.4's architecture, changed where
§4.2 as written misses Table III. Each change is a flag, documented beside the equation it
departs from; the learner only commands the arm and looks (no model Jacobian, no internals).

- anchor (Eq. 23): linearise sub-cluster j around where its own centre is *seen*, v^j (u_t at
  creation, re-observed whenever Eq. (22) moves theta^j: one extra move per updated centre), so
  theta_0 = theta^j + A^j (u_t - v^j) instead of around w_mu.
- jacobian = "rls" (Eq. 26): A^j = Q R^-1 by least squares with forgetting over the displacement
  pairs of the moves the arm makes (coarse: from the anchor; fine), R = sum lambda^k dv dv^T + ridge,
  Q = sum lambda^k dtheta dv^T; "eq26" keeps the rank-one step.
- explore (Eq. 24): a Gaussian joint perturbation (std, normalised) added to the training fine
  move, so every image direction is excited (drawn per seed before training).
- min_moves (§4.4): at test time only sub-clusters whose Jacobian has seen that many moves compete
  (all compete where none has).
- anchor_radius (§4.4): only sub-clusters whose anchor v^j is within this distance (normalised
  image units) of the winner's nearest anchor to the target compete: the linearisation of Eq. (23)
  is good near its anchor only, and the error after one fine step grows with ||u_t - v^j||.
- max_cond_ratio (§4.4): only sub-clusters whose A has cond(A) within this factor of the winner's
  best compete (the tail of LA / MA came from ill-conditioned Jacobians); 0 turns it off.
- backtracks (Eq. 28): a test fine step that made the image error worse is halved, up to n times,
  and undone if it is still worse (the arm goes back), so the image error never grows.
- broyden (Eq. 28): each reach refines its own copy of the chosen A from every fine move it tries
  (Broyden's secant update), so repeated fine steps converge instead of stalling where A was
  never excited; the network is not changed.
- online_anchor_eta (§5.2's online fine-tuning): while solving online, the anchors also learn the
  deployed plant's bias from each coarse move's error (see `adapt`); 0 turns it off.
- probe (Eq. 28): a reach is stalled when its fine step kept more than stall_ratio of an image
  error above stall_px. A stalled reach measures the image Jacobian J where it is, by one small
  move of each joint (6 robot moves), and continues with A = pinv(J) over the joints not on a
  limit, keeping its branch (up to `probe` times). It never acts before the second fine step, so
  Table III's one-fine-step figure is the network's alone.
- quadratic (Eqs. 23, 26, 28): each sub-cluster's local inverse is second order,
  theta(v) = theta^j + A d + H[d, d] / 2 with d = v - v^j, fitted by the same RLS over the
  displacement pairs with 14 features (the 4 of dv and the 10 differences of d_i d_j / 2, a larger
  ridge on these so it falls back to linear where data are few); the coarse move uses it, and the
  first fine step uses its Jacobian at the landing (A + H d0) instead of the constant A.
- limit_aware (§4.4): candidates whose coarse output leaves the limits are dropped when another
  is inside; components that push a joint already on its limit outward are dropped, and what is
  left of every coarse offset and fine step is scaled (direction kept) to stay inside, so no
  output leaves the limits and the hard limiter never acts.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List

import torch

from ..criteria import Candidates, choose
from ..errors import ConfigError
from ..linalg import mat_vec, solve_spd_right, written_out
from .base import TEST_TIME, Explores, UnitPlant, broyden_update, check_explore
from .reach import (Backtrack, Broyden, LandingJacobian, LimitAware, Probe, StallWatch, free_step,
                    step_into_limits)
from .sc_paper import SubclusterOptions, SubclusterSOM

JACOBIAN_RULES = ("rls", "eq26")
# quadratic: where the first fine step takes the model's Jacobian: at the anchor (the constant A),
# the landing v0, or midway to the target (v0 + u) / 2, where it is the model's own secant
# g(u) - g(v0) = J((v0 + u) / 2) (u - v0), exact for a quadratic
FINE_POINTS = ("anchor", "landing", "midpoint")
ONE_MOVED_SIGMA = 0.155  # sigma_sub up to this: exp(-1 / (2 sigma^2)) < 1e-9, so Eq. (22) moves beta alone
QUAD_SCALE = 0.1  # quadratic: the products d_i d_j are divided by this (normalised px, ~a neuron's cell,
# ~14 px) so the quadratic features are as large as dv and ridge_quad reads in the units of ridge


def quad_index(device=None, dtype=None) -> torch.Tensor:
    """E [10, 4, 4] with phi_p(d) = 1/2 sum_km E_pkm d_k d_m: the 10 unique products d_i^2 / 2 (i = j)
    and d_i d_j (i < j); the derivative is dphi_p / dd_k = sum_m E_pkm d_m."""
    i, j = torch.triu_indices(4, 4)
    E = torch.zeros(10, 4, 4, device=device, dtype=dtype)
    E[torch.arange(10), i, j] = 1.0
    E[torch.arange(10), j, i] = 1.0
    return E


def sym_products(E: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """sum_km E_pkm a_k b_m: a, b [..., 4] -> [..., 10] (a_i b_i, and a_i b_j + a_j b_i for i < j).
    Eagerly (and for small batches) a matmul, few ops; compiled, the products themselves, which
    inductor fuses (the matmul was an extern GEMM call, [B, 16] x [16, 10], ~8 % of a compiled
    10-seed sc step). Each sum has at most two nonzero terms, so both are the same sums."""
    if not written_out(a.shape[:-1].numel()):
        return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2) @ E.flatten(1).T
    rows = []
    for i in range(4):  # quad_index's order: (0, 0), (0, 1), ..., (3, 3)
        rows += [a[..., i:i + 1] * b[..., i:i + 1], a[..., i:i + 1] * b[..., i + 1:] + b[..., i:i + 1] * a[..., i + 1:]]
    return torch.cat(rows, dim=-1)


def quad_features(E: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """[d, phi(d) / QUAD_SCALE]: d [..., 4] -> [..., 14] (a pair's features are f(d_b) - f(d_a))."""
    phi = sym_products(E, d, d)  # [..., 10]: sum_km E_pkm d_k d_m
    return torch.cat([d, phi * (0.5 / QUAD_SCALE)], dim=-1)


def quad_dphi(E: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """dphi/dd / QUAD_SCALE at d [..., 4] -> [..., 10, 4] (E_pkm d_m, E symmetric in k, m).
    Compiled, the sums themselves (each has at most one nonzero term, so the same numbers; the
    matmul was an extern call per step)."""
    if torch.compiler.is_compiling():
        return (E * d[..., None, None, :]).sum(-1) / QUAD_SCALE
    return (d @ E.flatten(0, 1).T).unflatten(-1, (10, 4)) / QUAD_SCALE


def quad_jacobian(E: torch.Tensor, M: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
    """dtheta/dv of theta = M f(d) at d [..., 4]: M [..., 6, 14] -> [..., 6, 4] (A + H d)."""
    return M[..., :4] + M[..., 4:] @ quad_dphi(E, d)


def shift_quadratic(E: torch.Tensor, R: torch.Tensor, Q: torch.Tensor, M: torch.Tensor, delta: torch.Tensor):
    """Re-centre a quadratic RLS on an anchor moved by delta [..., 4]: with d = d' + delta a pair's
    features are f = T f', T = [[I, 0], [B, I]], B = dphi/dd at delta (/ QUAD_SCALE), so the same
    pairs give R' = T^-1 R T^-T, Q' = Q T^-T and M' = M T (exact: the fit is unchanged).
    R [..., 14, 14], Q, M [..., 6, 14] -> (R', Q', M')."""
    B = quad_dphi(E, delta)  # [..., 10, 4]
    T = torch.eye(14, device=R.device, dtype=R.dtype).expand(*B.shape[:-2], 14, 14).clone()
    T_inv = T.clone()
    T[..., 4:, :4] = B
    T_inv[..., 4:, :4] = -B
    return T_inv @ R @ T_inv.transpose(-1, -2), Q @ T_inv.transpose(-1, -2), M @ T


@dataclass
class SCOptions(SubclusterOptions):
    """`model=sc`: §4.2's options and each change of the module docstring behind its own flag
    (results/ablations.md).  TEST_TIME fields may change on a trained network (evaluate's reach.<option>)."""

    sigma: List[float] = field(default_factory=lambda: [3.0, 0.3])  # Eq. (16): a wide final spread contracts w
    anchor: bool = True  # Eq. (23) around the sub-cluster's own image anchor v^j
    jacobian: str = "rls"  # Eq. (26): rls | eq26
    forget: float = 0.9  # RLS forgetting factor
    ridge: float = 1e-4  # RLS ridge (normalised px^2)
    explore: float = 0.05  # Eq. (24): std of the joint perturbation on training fine moves (normalised)
    quadratic: bool = True  # Eqs. (23), (26): a second-order local inverse theta^j + A d + H[d, d] / 2 by RLS (module docstring)
    ridge_quad: float = 1.0  # ... RLS ridge on its quadratic coefficients (features scaled by QUAD_SCALE)
    fine_point: str = field(default="landing", metadata=TEST_TIME)  # ... where Eq. (28)'s first fine step (and the training fine move) takes its Jacobian: anchor | landing | midpoint
    track_error: float = 0.2  # rate of each sub-cluster's running mean coarse image error on training targets (0: off)
    online_anchor_eta: float = 0.5  # online learning: anchors learn the plant's bias from coarse errors (0: off)
    online_anchor_sigma: float = 1.5  # ... over the lattice neighbours, exp(-d^2 / sigma^2)
    min_moves: int = field(default=50, metadata=TEST_TIME)  # A trained on fewer displacement pairs does not compete
    anchor_radius: float = field(default=0.05, metadata=TEST_TIME)  # only anchors this near the nearest compete (normalised px; 0: off)
    max_cond_ratio: float = field(default=2.0, metadata=TEST_TIME)  # only cond(A) <= ratio x the neuron's best competes (0: off)
    max_error_ratio: float = field(default=1.5, metadata=TEST_TIME)  # with track_error: only err <= ratio x the neuron's best compete (0: off)
    limit_aware: bool = field(default=True, metadata=TEST_TIME)  # keep every output inside the limits
    backtracks: int = field(default=3, metadata=TEST_TIME)  # halvings of a fine step that made the error worse
    broyden: bool = field(default=True, metadata=TEST_TIME)  # each reach refines its own A (secant)
    probe: int = field(default=3, metadata=TEST_TIME)  # a stalled reach measures J by joint probes, up to n times
    probe_step: float = field(default=0.01, metadata=TEST_TIME)  # ... each probe moves one joint this far (normalised)
    stall_ratio: float = field(default=0.5, metadata=TEST_TIME)  # stalled: a fine step kept more than this of the error
    stall_px: float = field(default=0.3, metadata=TEST_TIME)  # ... and left more than this (px): above the noise floor

    def check(self) -> None:
        super().check()
        if self.jacobian not in JACOBIAN_RULES:
            raise ConfigError(f"model.jacobian {self.jacobian!r} not supported. Available: {', '.join(JACOBIAN_RULES)}")
        if not 0 < self.forget <= 1:
            raise ConfigError(f"model.forget must be in (0, 1], got {self.forget}")
        if not self.ridge > 0:
            raise ConfigError(f"model.ridge must be > 0, got {self.ridge}")
        if self.fine_point not in FINE_POINTS:
            raise ConfigError(f"model.fine_point {self.fine_point!r} not supported. Available: {', '.join(FINE_POINTS)}")
        if not self.ridge_quad > 0:
            raise ConfigError(f"model.ridge_quad must be > 0, got {self.ridge_quad}")
        if self.quadratic and (self.jacobian != "rls" or not self.anchor):
            raise ConfigError(f"model.quadratic needs model.jacobian=rls and model.anchor=true, "
                              f"got {self.jacobian}, {self.anchor}")
        check_explore(self.explore)
        if self.min_moves < 0 or self.backtracks < 0:
            raise ConfigError(f"model.min_moves and model.backtracks must be >= 0, got {self.min_moves}, {self.backtracks}")
        if self.max_cond_ratio < 0 or (0 < self.max_cond_ratio < 1):
            raise ConfigError(f"model.max_cond_ratio must be 0 (off) or >= 1, got {self.max_cond_ratio}")
        if self.anchor_radius < 0:
            raise ConfigError(f"model.anchor_radius must be >= 0 (normalised image units; 0: off), got {self.anchor_radius}")
        if self.online_anchor_eta < 0 or not self.online_anchor_sigma > 0:
            raise ConfigError(f"model.online_anchor_eta must be >= 0 and model.online_anchor_sigma > 0, "
                              f"got {self.online_anchor_eta}, {self.online_anchor_sigma}")
        if not 0 < self.stall_ratio <= 1 or not self.stall_px >= 0:
            raise ConfigError(f"model.stall_ratio must be in (0, 1] and model.stall_px >= 0, "
                              f"got {self.stall_ratio}, {self.stall_px}")
        if not 0 <= self.track_error <= 1 or self.max_error_ratio < 0 or (0 < self.max_error_ratio < 1):
            raise ConfigError(f"model.track_error must be in [0, 1] and model.max_error_ratio 0 or >= 1, "
                              f"got {self.track_error}, {self.max_error_ratio}")
        if self.probe < 0 or not 0 < self.probe_step <= 0.5:
            raise ConfigError(f"model.probe must be >= 0 and model.probe_step in (0, 0.5], got {self.probe}, {self.probe_step}")


class RedundantSOM(Explores, SubclusterSOM):
    """State adds v [S, L, C, 4] (image anchors), R [S, L, C, F, F], Q [S, L, C, 6, F] (RLS
    statistics over F features: 4, or 14 with quadratic) and pairs [S, L, C] (displacement pairs
    each A^j has learnt from); quadratic adds M [S, L, C, 6, 14], the model theta = theta^j +
    M f(v - v^j) (f = quad_features; re-centred whenever Eq. (22) moves the anchor, see
    shift_quadratic), and A = M[..., :4] is then its Jacobian at the anchor."""

    name = "sc"
    Options = SCOptions
    REMOVED_OPTIONS = {"fine_jacobian": False, "forget_fine": 0.0, "branch_anchor": 0.0,
                       "branch_pool": None,  # None: any value (it acted only with branch_anchor > 0)
                       "coarse_pairs": True, "restarts": 0}
    BANK = ("theta", "A", "v", "R", "Q", "pairs")
    QUAD_BANK = ("M",)  # quadratic: the second-order model

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.n_features = 14 if self.quadratic else 4  # F: the RLS regresses dtheta on F features
        self.E = quad_index(self.device, self.dtype)
        if self.quadratic:
            self.BANK = self.BANK + self.QUAD_BANK
        if self.track_error > 0:
            self.BANK = self.BANK + ("err",)

    def reach_parts(self, own_query: bool = True) -> List:
        """Eq. (28)'s refinements, in the order they act (see vmc_torch.learners.reach)."""
        parts = []
        if self.probe:
            parts.append(StallWatch(self.stall_ratio, self.stall_px))
        if self.probe:
            parts.append(Probe(self.probe, self.probe_step))
        if self.quadratic and self.fine_point != "anchor" and own_query:  # first: Probe may replace its A later
            parts.insert(0, LandingJacobian(self.fine_point == "midpoint"))
        if self.limit_aware:
            parts.append(LimitAware())
        if self.backtracks:
            parts.append(Backtrack(self.backtracks))
        if self.broyden:
            parts.append(Broyden())
        return parts

    def state_shapes(self):
        S, L, n, F = self.n_seeds, self.lattice.size, self.n_joints, self.n_features
        return {**super().state_shapes(), "v": (S, L, None, 4), "R": (S, L, None, F, F),
                "Q": (S, L, None, n, F), "pairs": (S, L, None),
                **({"M": (S, L, None, n, F)} if self.quadratic else {}),
                **({"err": (S, L, None)} if self.track_error > 0 else {})}

    def load_state_dict(self, state, copy: bool = True) -> None:
        if "moves" in state and "pairs" not in state:  # checkpoints from before the rename
            state = {**state, "pairs": state["moves"]}
        super().load_state_dict(state, copy)

    def init_state(self, generators: List[torch.Generator]) -> None:
        super().init_state(generators)
        S, L, C, n = self.n_seeds, self.lattice.size, self.capacity, self.n_joints
        z = lambda *shape: torch.zeros(S, L, C, *shape, device=self.device, dtype=self.dtype)
        F = self.n_features
        self.state.update(v=z(4), R=self._ridge_eye(S, L, C, n=F), Q=z(n, F), pairs=z())
        if self.quadratic:
            self.state.update(M=z(n, F))
        if self.track_error > 0:
            self.state.update(err=z())

    def _ridge_diag(self, n: int = 4) -> torch.Tensor:
        """The RLS ridge's diagonal [n]: ridge on the 4 linear features, ridge_quad on the quadratic ones."""
        diag = torch.full((n,), self.ridge, device=self.device, dtype=self.dtype)
        if n > 4:
            diag[4:] = diag[4:] * (self.ridge_quad / self.ridge)
        return diag

    def _ridge_eye(self, *lead, n: int = 4) -> torch.Tensor:
        """The RLS ridge [*lead, n, n] (diagonal, `_ridge_diag`)."""
        return torch.diag_embed(self._ridge_diag(n)).expand(*lead, n, n).clone()

    def grow(self, capacity: int) -> None:
        old = self.capacity
        super().grow(capacity)
        if self.capacity > old:  # a padded slot's R is the ridge, so it stays invertible
            self.state["R"][:, :, old:] = self._ridge_eye(1, 1, 1, n=self.n_features)

    # ------------------------------------------------------------------ training hooks
    def new_subclusters(self, bank, new, mu, beta, N, u_t, theta_t, pack) -> None:
        super().new_subclusters(bank, new, mu, beta, N, u_t, theta_t, pack)
        m = new.unsqueeze(-1)
        bank["v"] = torch.where(m, pack.spread(u_t), bank["v"])  # the anchor: where theta_t was seen
        R0 = self._ridge_eye(*new.shape, n=self.n_features)
        M0 = bank["A"]
        if self.quadratic:  # linear at creation: M = [A, 0]
            M0 = torch.cat([M0, M0.new_zeros(*M0.shape[:-1], 10)], dim=-1)
            bank["M"] = torch.where(m.unsqueeze(-1), M0, bank["M"])
        bank["R"] = torch.where(m.unsqueeze(-1), R0, bank["R"])
        # Q = M0 R0, so Q R^-1 = A (M) at creation: R0 is diagonal, so a column scaling (exactly the
        # product; a batched GEMM over the window was ~7 % of a compiled 10-seed step)
        bank["Q"] = torch.where(m.unsqueeze(-1), M0 * self._ridge_diag(self.n_features), bank["Q"])
        bank["pairs"] = torch.where(new, torch.zeros_like(bank["pairs"]), bank["pairs"])

    def after_clustering(self, bank, h_sub, live, plant: UnitPlant, pack, beta):
        """Re-observe every centre Eq. (22) moved: one robot move each (-> moves [S])."""
        if not self.anchor:
            return 0.0
        moved = live & (h_sub > 1e-9)
        rows = pack.row(beta)  # [S]: each seed's row of Eq. (21)'s beta
        if self.sigma_sub > ONE_MOVED_SIGMA:
            v, _ = plant.observe(bank["theta"])
            v = torch.where(moved.unsqueeze(-1), v, bank["v"])
        else:  # only beta can move (ONE_MOVED_SIGMA): look at those S centres, not at every row
            seen = plant.observe(bank["theta"][rows])[0]
            v = bank["v"].index_put((rows,), torch.where(moved[rows].unsqueeze(-1), seen, bank["v"][rows]))
        if self.quadratic:  # the model is around the anchor: re-centre it where the anchor moved
            self._recentre(bank, v - bank["v"], rows)
        bank["v"] = v
        return pack.seed_sum(moved.to(self.dtype))

    def _recentre(self, bank, delta, rows) -> None:
        """shift_quadratic on the rows whose anchor moved by delta [P, 4] (0 elsewhere). With
        sigma_sub <= ONE_MOVED_SIGMA only Eq. (22)'s beta can move (rows [S]: each seed's beta; a
        zero delta shifts nothing, exactly), so only those rows are shifted: the same result,
        without 14 x 14 products over every row."""
        if self.sigma_sub > ONE_MOVED_SIGMA:
            bank["R"], bank["Q"], bank["M"] = shift_quadratic(self.E, bank["R"], bank["Q"], bank["M"], delta)
        else:
            R, Q, M = shift_quadratic(self.E, bank["R"][rows], bank["Q"][rows], bank["M"][rows], delta[rows])
            bank["R"], bank["Q"], bank["M"] = (bank["R"].index_put((rows,), R), bank["Q"].index_put((rows,), Q),
                                               bank["M"].index_put((rows,), M))
        bank["A"] = bank["M"][..., :4]

    def coarse_anchor(self, bank, mu, pack) -> torch.Tensor:
        return bank["v"] if self.anchor else super().coarse_anchor(bank, mu, pack)

    def coarse_offset(self, bank, mu, u, pack) -> torch.Tensor:
        if not self.quadratic:
            return super().coarse_offset(bank, mu, u, pack)
        return mat_vec(bank["M"], quad_features(self.E, u - bank["v"]))

    def fine_step(self, bank, v0, u) -> torch.Tensor:
        if not self.quadratic or self.fine_point == "anchor":
            return super().fine_step(bank, v0, u)
        e = u - v0
        at = v0 + e / 2 if self.fine_point == "midpoint" else v0
        # J(at) e = M [e, dphi(at) e]: dphi(at) e = sum_km E_pkm e_k at_m (vectors, not the 6 x 4 J)
        bilinear = sym_products(self.E, e, at - bank["v"])
        return mat_vec(bank["M"], torch.cat([e, bilinear / QUAD_SCALE], dim=-1))

    def fine_excitation(self, streams, pack) -> torch.Tensor | float:
        explore = streams.get("explore")
        return 0.0 if explore is None else pack.spread(explore)  # the same perturbation for each slot

    def learn_jacobians(self, bank, live, u_t, theta0, v0, theta1, v1, lr) -> None:
        if self.jacobian == "eq26":
            super().learn_jacobians(bank, live, u_t, theta0, v0, theta1, v1, lr)
            bank["pairs"] = bank["pairs"] + live
            return
        if self.track_error > 0:  # (before the pair count below grows: its first value at once)
            self._track_error(bank, live, u_t, v0)
        if self.quadratic:
            self._learn_quadratic(bank, live, theta0, v0, theta1, v1)
            return
        # the displacement pairs of this step's moves: coarse (from the anchor) and fine
        pairs = [(theta1 - theta0, v1 - v0)]
        if self.anchor:  # the coarse pair, from the anchor to the landing
            pairs.append((theta0 - bank["theta"], v0 - bank["v"]))
        self._rls(bank, live, "A", "R", "Q", pairs, self.forget)
        bank["pairs"] = bank["pairs"] + live * len(pairs)

    def _track_error(self, bank, live, u_t, v0) -> None:
        """Running mean of the coarse move's image error (track_error > 0); its first value at once."""
        e = (v0 - u_t).norm(dim=-1)
        upd = torch.where(bank["pairs"] > 0, torch.lerp(bank["err"], e, self.track_error), e)
        bank["err"] = torch.where(live, upd, bank["err"])

    def _learn_quadratic(self, bank, live, theta0, v0, theta1, v1) -> None:
        """quadratic: the RLS of M over the pair features f(d_b) - f(d_a) (d = v - v^j) of the fine
        pair and the coarse pair from the anchor (f(0) = 0); A = M[..., :4]."""
        f0 = quad_features(self.E, v0 - bank["v"])
        pairs = [(theta1 - theta0, quad_features(self.E, v1 - bank["v"]) - f0), (theta0 - bank["theta"], f0)]
        self._rls(bank, live, "M", "R", "Q", pairs, self.forget)
        bank["A"] = torch.where(live[..., None, None], bank["M"][..., :4], bank["A"])
        bank["pairs"] = bank["pairs"] + live * len(pairs)

    def _rls(self, bank, live, kA, kR, kQ, pairs, forget: float) -> None:
        """One forgetting step of least squares A = Q R^-1 over the displacement pairs [(dtheta, dv)]
        (dv: the pair's F features)."""
        lam = forget ** len(pairs)
        m = live[..., None, None]
        R, Q = bank[kR], bank[kQ]
        R_new, Q_new = lam * R + (1 - lam) * self._ridge_eye(n=R.shape[-1]), lam * Q  # the ridge decays back in: R stays invertible
        for dtheta, dv in pairs:
            R_new = R_new + dv.unsqueeze(-1) * dv.unsqueeze(-2)
            Q_new = Q_new + dtheta.unsqueeze(-1) * dv.unsqueeze(-2)
        bank[kR] = torch.where(m, R_new, R)
        bank[kQ] = torch.where(m, Q_new, Q)
        # Q R^-1: R is positive definite by construction (ridge); compiled, written out (linalg)
        bank[kA] = torch.where(m, solve_spd_right(bank[kR], bank[kQ]), bank[kA])

    # ------------------------------------------------------------------ online learning
    @torch.no_grad()
    def adapt(self, u: torch.Tensor, result, plant: UnitPlant, criterion="la", theta_current=None) -> None:
        """Online learning while solving: Eq. (26) on the chosen sub-cluster (as sc_paper), then,
        with online_anchor_eta > 0, the anchors learn the plant's bias from the coarse move.

        On a plant that differs from the one trained on, theta^j is seen at v^j + b, so the coarse
        move lands near u + b: its error e = v0 - u measures b with no extra move. Every live
        sub-cluster similar to the chosen one (within K, §4.5) of the winner and its lattice
        neighbours gets v^j += eta h e, h = exp(-||gamma - mu||^2 / sigma^2); skipped where
        ||e|| > 0.2 (a coarse move the limits cut short).  u [S, T, 4] unit."""
        if self.online_anchor_eta > 0 and self.anchor:
            c, mu = self.candidates(u, theta_current)
            beta = choose(c, criterion)  # [S, T]: the choice the reach made
            idx = self.seeds.view(-1, 1)
            th_b = self.state["theta"][idx, mu, beta]  # [S, T, 6]
            e = result.v[0] - u  # [S, T, 4]
            ok = (e.norm(dim=-1) <= 0.2).to(self.dtype)  # [S, T]
            th = self.state["theta"]  # [S, L, C, 6]
            live = torch.arange(self.capacity, device=self.device) < self.state["count"].unsqueeze(-1)
            h = torch.exp(-self.lattice.dist2[mu] / self.online_anchor_sigma ** 2)  # [S, T, L]
            similar = (th.unsqueeze(1) - th_b[:, :, None, None]).norm(dim=-1) < self.K  # [S, T, L, C]
            w = self.online_anchor_eta * h.unsqueeze(-1) * (live.unsqueeze(1) & similar) * ok[..., None, None]
            self.state["v"] = self.state["v"] + torch.einsum("stlc,std->slcd", w, e)  # quadratic: M moves with it
        super().adapt(u, result, plant, criterion, theta_current)

    def learn_move(self, mu, beta, result, rate: float) -> None:
        """Eq. (26) from the first fine move; quadratic: the secant step on M over the move's
        feature change df = f(v1 - v^j) - f(v0 - v^j) (the RLS pair of training), so M predicts the
        move just seen (a step on A alone, dtheta - A dv, would count the quadratic part's share twice)."""
        if not self.quadratic:
            return super().learn_move(mu, beta, result, rate)
        idx = self.seeds.view(-1, 1)
        anchor = self.state["v"][idx, mu, beta]  # [S, T, 4]
        df = quad_features(self.E, result.v[1] - anchor) - quad_features(self.E, result.v[0] - anchor)
        M = broyden_update(self.state["M"][idx, mu, beta], result.theta[1] - result.theta[0], df, rate=rate)
        self.state["M"][idx, mu, beta] = M
        self.set_jacobian(mu, beta, M[..., :4])

    def update_jacobian(self, mu, beta, dtheta, dv, rate: float) -> None:
        """Eq. (26) on A; quadratic: the model's linear part M[..., :4] is A, and follows it (the
        online rule of `adapt`, `learn_move`, steps on M in its features instead)."""
        if not self.quadratic:
            return super().update_jacobian(mu, beta, dtheta, dv, rate)
        idx = self.seeds.view(-1, *([1] * (mu.dim() - 1)))
        A_old = self.state["A"][idx, mu, beta]
        super().update_jacobian(mu, beta, dtheta, dv, rate)
        self.state["M"][idx, mu, beta, :, :4] += self.state["A"][idx, mu, beta] - A_old

    # ------------------------------------------------------------------ solving
    def trained_only(self, mask: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """§4.4: only sub-clusters whose Jacobian has learnt from min_moves displacement pairs
        compete (all, where none has): mask [S, T, C] of the winners mu [S, T]."""
        if self.min_moves <= 0:
            return mask
        trained = mask & (self.gather_neuron("pairs", mu) >= self.min_moves)
        return torch.where(trained.any(-1, keepdim=True), trained, mask)

    def limit_scaled(self, theta_centre: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
        """limit_aware (§4.4): drop the offset's components that push a joint on its limit outward,
        then scale it (direction kept) so theta_centre + offset stays inside: [..., 6]."""
        if not self.limit_aware:
            return offset
        offset = free_step(theta_centre, offset)
        return offset * step_into_limits(theta_centre, offset).unsqueeze(-1)

    def candidates(self, u: torch.Tensor, theta_current=None):
        mu, th, A, mask, cond = self.winner_slots(u)
        mask = self.trained_only(mask, mu)
        v_anchor = self.gather_neuron("v", mu)  # [S, T, C, 4]
        if self.anchor_radius > 0 and self.anchor:  # the linearisation is good near its anchor only
            d = (u.unsqueeze(-2) - v_anchor).norm(dim=-1)  # [S, T, C]
            nearest = torch.where(mask, d, torch.full_like(d, float("inf"))).amin(-1, keepdim=True)
            mask = mask & (d <= nearest + self.anchor_radius)
        if self.max_cond_ratio > 0:  # only well-conditioned Jacobians compete: cond <= ratio x the best
            best = torch.where(mask, cond, torch.full_like(cond, float("inf"))).amin(-1, keepdim=True)
            mask = mask & (cond <= self.max_cond_ratio * best)
        if self.max_error_ratio > 0 and self.track_error > 0:  # only sub-clusters that landed well in training
            err = self.gather_neuron("err", mu)
            best = torch.where(mask, err, torch.full_like(err, float("inf"))).amin(-1, keepdim=True)
            mask = mask & (err <= self.max_error_ratio * best)
        if self.quadratic:  # Eq. (23) to second order around the anchor
            offset = mat_vec(self.gather_neuron("M", mu), quad_features(self.E, u.unsqueeze(-2) - v_anchor))
        elif self.anchor:  # Eq. (23) around the anchor v^j instead of w_mu
            offset = mat_vec(A, u.unsqueeze(-2) - v_anchor)
        else:  # Eq. (23) as §4.2 (the offset as theta0 - theta: its rounding as it always had)
            offset = self.coarse_outputs(u, mu, th, A) - th
        theta0 = th + offset
        if self.limit_aware:
            inside = mask & (theta0.abs() <= 1).all(-1)
            mask = torch.where(inside.any(-1, keepdim=True), inside, mask)
            theta0 = th + self.limit_scaled(th, offset)
        return Candidates(th, theta0, A, mask, cond, theta_current), mu

    def query_local(self, u: torch.Tensor, criterion="la", theta_current=None):
        """quadratic: `query`'s answer and the chosen sub-cluster's model Jacobian as a function of
        the image: -> (theta0 [S, T, 6], A [S, T, 6, 4], jacobian_at(v [S, T, 4]) -> [S, T, 6, 4])."""
        theta0, A, M, v_anchor = self.by_target_blocks(lambda c, mu: self._local(c, mu, criterion), u, theta_current, 1)
        return theta0, A, lambda v: quad_jacobian(self.E, M, v - v_anchor)

    def _local(self, c, mu, criterion):
        beta = choose(c, criterion)  # as ranked(.., 1)[0]: the query's choice
        idx = self.seeds.view(-1, 1)
        M, v_anchor = self.state["M"][idx, mu, beta], self.state["v"][idx, mu, beta]  # [S, T, 6, 14], [S, T, 4]
        return self.pick(c.theta0, beta), self.pick(c.A, beta), M, v_anchor
