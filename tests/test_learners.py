"""Tests for vmc_torch.learners (KSOM §3, SubclusterSOM §4.2), vmc_torch.criteria (§4.4) and the
reach loop (Eqs. 27-28).  The learners are compared against plain per-sample, per-neuron loops
written here from the paper's equations.  Fast: float64, tiny lattices, a few seconds on a CPU.
"""
import math

import numpy as np
import pytest
import torch

from vmc_torch.criteria import Candidates, choose, condition_number
from vmc_torch.lattice import Lattice
from vmc_torch.errors import ConfigError
from vmc_torch.learners import KSOM, SubclusterSOM, UnitPlant, build_learner
from vmc_torch.learners.ksom import self_motion
from vmc_torch.plant import Plant
from vmc_torch.pipeline import draw_streams, join_seeds, make_training_data, seed_generators

F64 = torch.float64
SCHED = {"eta_w": [0.5, 0.1], "eta_t": [0.5, 0.2], "eta_a": [0.9, 0.5], "sigma": [1.0, 0.3]}
TOL = 1e-6


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def plant():
    return Plant.default(device="cpu", dtype=F64)


@pytest.fixture(scope="module")
def data40(plant):
    """40 workspace samples in unit coordinates: (u [1, 40, 4], theta [1, 40, 6])."""
    g = torch.Generator().manual_seed(1234)
    theta, _, u = plant.sample_workspace(40, generator=g, chunk=4096)
    n = plant.normaliser
    return n.u_to_unit(u).unsqueeze(0), n.theta_to_unit(theta).unsqueeze(0)


@pytest.fixture(scope="module")
def data_pairs(plant):
    """60 samples: 30 workspace samples, each followed by a nearby configuration (theta + 0.06 N(0,1)
    in unit joint space, u observed there) so that the same neuron tends to win again and the
    sub-cluster update Case II(b) happens as well as creation.  (u [1, 60, 4], theta [1, 60, 6])."""
    g = torch.Generator().manual_seed(99)
    theta, _, _ = plant.sample_workspace(30, generator=g, chunk=4096)
    up = UnitPlant(plant, limiter=True)
    th = plant.normaliser.theta_to_unit(theta)
    near = (th + 0.06 * torch.randn(th.shape, generator=g, dtype=F64)).clamp(-1, 1)
    th_all = torch.stack([th, near], dim=1).reshape(60, 6)
    u_all, _ = up.observe(th_all)
    return u_all.unsqueeze(0), th_all.unsqueeze(0)


# ------------------------------------------------------------------------------------ helpers
def _coords(sides):
    """Lattice positions of neuron l = (i * s1 + j) * s2 + k, computed independently."""
    s0, s1, s2 = sides
    return np.array([[l // (s1 * s2), (l // s2) % s1, l % s2] for l in range(s0 * s1 * s2)], dtype=float)


def _eta(pair, t, t_max):
    """Eq. (16)."""
    a, b = pair
    return a * (b / a) ** (t / t_max)


class NpPlant:
    """The same UnitPlant, called one vector at a time from numpy."""

    def __init__(self, up):
        self.up = up
        self.n_clamped = 0

    def command(self, th):
        out, outside = self.up.command(torch.tensor(th, dtype=F64))
        self.n_clamped += int(bool(outside)) if self.up.limiter else 0
        return out.numpy().copy()

    def observe(self, th):
        v, _ = self.up.observe(torch.tensor(th, dtype=F64))
        return v.numpy().copy()


def ksom_reference(w, theta, A, u_train, sides, sched, t_max, plant: NpPlant, theta_limit=True,
                   explore=None, margin=0.0, own_error=False, pull=0.0):
    """§3, Eqs. (6)-(16), one sample and one neuron at a time; all updates from the old parameters.
    theta_limit: Eq. (14) followed by a hard limiter, theta_gamma clipped to [-1, 1]; explore [N, 6]:
    added to each step's fine move (Eq. 8); margin: both moves clipped to [-(1 - margin), 1 - margin] first;
    own_error: Eqs. (11)-(12) with neuron g's own prediction in the brackets, weighted by h_g (not h_g / s);
    pull: that bracket minus pull * (theta_g - A_g (A_g^T A_g + 1e-4 I)^-1 A_g^T theta_g)."""
    w, theta, A = w.copy(), theta.copy(), A.copy()
    coords = _coords(sides)
    L = w.shape[0]
    for t in range(u_train.shape[0]):
        u = u_train[t]
        eta_w, eta_t, eta_a, sigma = (_eta(sched[k], t, t_max) for k in ("eta_w", "eta_t", "eta_a", "sigma"))
        mu = min(range(L), key=lambda g: math.sqrt(sum((u[i] - w[g, i]) ** 2 for i in range(4))))  # Eq. (6)
        h = np.array([math.exp(-np.sum((coords[mu] - coords[g]) ** 2) / (2 * sigma ** 2)) for g in range(L)])
        s = h.sum()
        theta0 = np.zeros(6)
        A_bar = np.zeros((6, 4))
        for g in range(L):
            theta0 += h[g] * (theta[g] + A[g] @ (u - w[g]))  # Eq. (7)
            A_bar += h[g] * A[g]
        theta0, A_bar = theta0 / s, A_bar / s
        inner = (lambda th: np.clip(th, margin - 1, 1 - margin)) if margin > 0 else (lambda th: th)
        theta0 = plant.command(inner(theta0))
        v0 = plant.observe(theta0)
        theta1 = plant.command(inner(theta0 + A_bar @ (u - v0) + (0.0 if explore is None else explore[t])))  # Eq. (8)
        v1 = plant.observe(theta1)
        dv = v1 - v0  # Eq. (9)
        dth = theta1 - theta0  # Eq. (10)
        inner11 = np.zeros(6)
        inner12 = np.zeros(6)
        for g in range(L):
            inner11 += h[g] * (theta[g] + A[g] @ (v0 - w[g]))
            inner12 += h[g] * (A[g] @ dv)
        inner11, inner12 = inner11 / s, inner12 / s
        dv2 = float(dv @ dv)
        new_w, new_theta, new_A = w.copy(), theta.copy(), A.copy()
        for g in range(L):
            if own_error:
                d_theta = h[g] * (theta0 - theta[g] - A[g] @ (v0 - w[g])
                                  - pull * (theta[g] - A[g] @ np.linalg.solve(A[g].T @ A[g] + 1e-4 * np.eye(4),
                                                                             A[g].T @ theta[g])))
                d_A = h[g] / dv2 * np.outer(dth - A[g] @ dv, dv) if dv2 > 1e-12 else np.zeros((6, 4))
            else:
                d_theta = h[g] / s * (theta0 - inner11)  # Eq. (11)
                d_A = h[g] / (s * dv2) * np.outer(dth - inner12, dv) if dv2 > 1e-12 else np.zeros((6, 4))  # (12)
            new_w[g] = w[g] + eta_w * h[g] * (u - w[g])  # Eq. (13)
            new_theta[g] = theta[g] + eta_t * d_theta  # Eq. (14)
            if theta_limit:
                new_theta[g] = np.clip(new_theta[g], -1.0, 1.0)
            new_A[g] = A[g] + eta_a * d_A  # Eq. (15)
        w, theta, A = new_w, new_theta, new_A
    return w, theta, A


def subcluster_reference(w, A0, u_train, theta_train, sides, sched, t_max, K, sigma_sub, a_init,
                         plant: NpPlant):
    """§4.2 steps 3-7 literally, with Python lists of sub-clusters [theta_j, A_j] per neuron."""
    w = w.copy()
    coords = _coords(sides)
    L = w.shape[0]
    bank = [[] for _ in range(L)]
    stats = {"create": 0, "update": 0, "update_multi": 0, "copy_nearest": 0}
    for t in range(u_train.shape[0]):
        u, th_t = u_train[t], theta_train[t]
        eta_w, eta_t, eta_a, sigma = (_eta(sched[k], t, t_max) for k in ("eta_w", "eta_t", "eta_a", "sigma"))
        # step 3: Eq. (6) and Eq. (13)
        mu = min(range(L), key=lambda g: float(np.linalg.norm(u - w[g])))
        for g in range(L):
            h = math.exp(-np.sum((coords[mu] - coords[g]) ** 2) / (2 * sigma ** 2))
            w[g] = w[g] + eta_w * h * (u - w[g])
        subs = bank[mu]
        # step 4
        if len(subs) == 0:  # Case I
            subs.append([th_t.copy(), A0[mu].copy()])
            stats["create"] += 1
        else:  # Case II
            d = [float(np.linalg.norm(c[0] - th_t)) for c in subs]
            beta = int(np.argmin(d))  # Eq. (21)
            if d[beta] < K:  # II(b), Eq. (22)
                for j, c in enumerate(subs):
                    hb = math.exp(-((beta - j) ** 2) / (2 * sigma_sub ** 2))
                    c[0] = c[0] + eta_t * hb * (th_t - c[0])
                stats["update"] += 1
                stats["update_multi"] += len(subs) > 1
            else:  # II(c) (d_min == K: documented choice, create)
                A_new = subs[beta][1].copy() if a_init == "nearest" else A0[mu].copy()
                subs.append([th_t.copy(), A_new])
                stats["create"] += 1
                stats["copy_nearest"] += a_init == "nearest"
        # steps 5-7 for every sub-cluster of the winner, with the updated w_mu
        for c in subs:
            th_j, A_j = c
            theta0 = plant.command(th_j + A_j @ (u - w[mu]))  # Eq. (23)
            v0 = plant.observe(theta0)
            theta1 = plant.command(theta0 + A_j @ (u - v0))  # Eq. (24)
            v1 = plant.observe(theta1)
            dv = v1 - v0
            dth = theta1 - theta0
            dv2 = float(dv @ dv)
            if dv2 > 1e-12:
                c[1] = A_j + eta_a / dv2 * np.outer(dth - A_j @ dv, dv)  # Eq. (26)
    return w, bank, stats


def _np(x):
    return x.detach().cpu().numpy()


def _maxdiff(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) if np.size(a) else 0.0


# ------------------------------------------------------------------------------------ 1. KSOM
@pytest.mark.parametrize("limiter,theta_init,theta_limit,explore,margin,own_error,pull", [
    (True, "centre", True, 0.0, 0.0, False, 0.0), (False, "centre", True, 0.0, 0.0, False, 0.0),
    (True, "uniform", False, 0.0, 0.0, False, 0.0), (False, "uniform", False, 0.0, 0.0, False, 0.0),
    (True, "centre", False, 0.2, 0.0, False, 0.0), (True, "uniform", False, 0.2, 0.3, False, 0.0),
    (True, "centre", True, 0.2, 0.1, True, 0.0), (False, "uniform", False, 0.0, 0.0, True, 0.0),
    (True, "centre", True, 0.2, 0.1, True, 0.3), (False, "uniform", False, 0.0, 0.0, True, 0.3)])
def test_ksom_matches_per_neuron_reference(plant, data40, limiter, theta_init, theta_limit, explore, margin,
                                           own_error, pull):
    u, th = data40
    N = u.shape[1]
    sides = (2, 2, 2)
    learner = KSOM(1, N, lattice=list(sides), **SCHED, a_init_scale=0.5, dtype=F64, theta_init=theta_init,
                   theta_limit=theta_limit, explore=explore, train_margin=margin, own_error=own_error,
                   self_motion_pull=pull)
    learner.init_state([torch.Generator().manual_seed(7)])
    init = {k: _np(v[0]).copy() for k, v in learner.state.items()}
    up = UnitPlant(plant, limiter=limiter)
    streams = learner.draw_streams(N, torch.Generator().manual_seed(3))  # {"explore": [N, 6]}
    assert streams["explore"].std() == pytest.approx(explore, rel=0.3, abs=1e-12)
    learner.fit(u, th, up, streams={k: v.unsqueeze(0) for k, v in streams.items()})
    options = dict(theta_limit=theta_limit, explore=_np(streams["explore"]), margin=margin,
                   own_error=own_error, pull=pull)

    def reference(ref_plant=None, **change):  # the per-neuron run of this case, with options changed
        return ksom_reference(init["w"], init["theta"], init["A"], _np(u[0]), sides, SCHED, N,
                              ref_plant or NpPlant(up), **{**options, **change})

    ref_plant = NpPlant(up)
    w, theta, A = reference(ref_plant)
    assert _maxdiff(_np(learner.state["w"][0]), w) <= TOL
    assert _maxdiff(_np(learner.state["theta"][0]), theta) <= TOL
    assert _maxdiff(_np(learner.state["A"][0]), A) <= TOL
    # the run actually learnt something (not a trivially equal no-op)
    assert _maxdiff(theta, init["theta"]) > 1e-3 and _maxdiff(A, init["A"]) > 1e-3
    if limiter and margin == 0:  # (inside the margin the plant's limiter has nothing left to cut)
        assert ref_plant.n_clamped > 0, "the limiter never acted: the limiter case is not exercised"
    if margin > 0:  # the training margin acted: without it (and §3's brackets) the same run learns another theta
        _, theta_m0, _ = reference(margin=0.0, own_error=False, pull=0.0)
        assert _maxdiff(theta, theta_m0) > 1e-3
    if pull:  # the pull acted: without it the same run learns another theta
        _, theta_p0, _ = reference(pull=0.0)
        assert _maxdiff(theta, theta_p0) > 1e-3
    if own_error and not pull:  # the own-error brackets differ from Eqs. (11)-(12)'s blended ones on this run
        _, theta_b, A_b = reference(own_error=False)
        assert _maxdiff(theta, theta_b) > 1e-3 and _maxdiff(A, A_b) > 1e-3


def test_self_motion_projection_hand_worked():
    """A with orthonormal columns e1..e4 of R^6: (I - A A^+) theta keeps theta's last two entries
    and zeroes the first four, up to the ridge's 1e-4 / (1 + 1e-4) of them; batched over leading dims."""
    A = torch.zeros(2, 6, 4, dtype=F64)
    A[:, :4, :4] = torch.eye(4, dtype=F64)
    A[1] *= 3.0  # scaled columns: the same subspace, the ridge's share 1e-4 / (9 + 1e-4)
    theta = torch.tensor([1.0, -2.0, 3.0, 0.5, 0.7, -0.9], dtype=F64).expand(2, 6)
    out = self_motion(A, theta)
    for i, scale2 in enumerate((1.0, 9.0)):
        expected = theta[i].clone()
        expected[:4] *= 1e-4 / (scale2 + 1e-4)
        assert torch.allclose(out[i], expected, rtol=0, atol=1e-12)
    with pytest.raises(ConfigError, match=r"model.self_motion_pull=0.1 needs model.own_error=true"):
        KSOM(1, 10, self_motion_pull=0.1)
    with pytest.raises(ConfigError, match=r"model.self_motion_pull must be a finite value >= 0, got -1.0"):
        KSOM(1, 10, own_error=True, self_motion_pull=-1.0)


@pytest.mark.parametrize("own_error", [False, True])
def test_ksom_window_matches_full_neighbourhood(plant, data40, own_error):
    """Late in training a step reads and updates only the neurons the winner reaches with
    h >= H_MIN (the window); the result equals the per-neuron reference over the whole lattice."""
    u, th = data40
    N, sides = u.shape[1], (4, 4, 4)
    sched = dict(SCHED, sigma=[0.6, 0.05])
    learner = KSOM(2, N, lattice=list(sides), **sched, a_init_scale=0.5, dtype=F64, own_error=own_error)
    learner.init_state([torch.Generator().manual_seed(7), torch.Generator().manual_seed(8)])
    init = {k: _np(v).copy() for k, v in learner.state.items()}
    up = UnitPlant(plant, limiter=True)
    sizes = []
    for t in range(N):  # one step at a time, recording the window each step used
        learner.train_step(torch.tensor(float(t), dtype=F64), u.expand(2, -1, -1)[:, t], th.expand(2, -1, -1)[:, t], up)
        sizes.append(64 if learner.window is None else learner.window.shape[0])
    assert sizes[0] == 64 and sizes[-1] == 1 and any(1 < n < 64 for n in sizes), sizes
    for s in range(2):
        w, theta, A = ksom_reference(init["w"][s], init["theta"][s], init["A"][s], _np(u[0]), sides, sched, N, NpPlant(up),
                                     theta_limit=learner.theta_limit,
                                     margin=learner.train_margin, own_error=own_error)
        assert _maxdiff(_np(learner.state["w"][s]), w) <= TOL
        assert _maxdiff(_np(learner.state["theta"][s]), theta) <= TOL
        assert _maxdiff(_np(learner.state["A"][s]), A) <= TOL


def test_ksom_theta_starts_at_range_centre():
    """Default initial conditions: every theta_gamma at the centre of the joint ranges (0), while w
    and A are the same U(-1, 1) / U(-a, a) draws as with theta_init="uniform"."""
    a = KSOM(2, 10, lattice=[3, 3, 3], **SCHED, dtype=F64)
    b = KSOM(2, 10, lattice=[3, 3, 3], **SCHED, theta_init="uniform", dtype=F64)
    for lr in (a, b):
        lr.init_state([torch.Generator().manual_seed(3), torch.Generator().manual_seed(4)])
    assert a.theta_init == "centre" and not a.theta_limit and a.limiter
    assert a.explore == 0.05 and a.train_margin == 0.1 and not a.own_error
    assert torch.equal(a.state["theta"], torch.zeros(2, 27, 6, dtype=F64))
    assert torch.equal(a.state["w"], b.state["w"]) and torch.equal(a.state["A"], b.state["A"])
    assert float(b.state["theta"].abs().max()) <= 1 and float(b.state["theta"].std()) > 0.4  # U(-1, 1): std 0.577
    assert float(a.state["A"].abs().max()) <= 0.1 and float(a.state["w"].abs().max()) <= 1
    with pytest.raises(ConfigError, match="model.theta_init 'middle' not supported. Available: centre, uniform"):
        KSOM(1, 10, theta_init="middle")
    with pytest.raises(ConfigError, match=r"model.explore must be a finite value >= 0 \(normalised joint std\), "
                                          r"got -0.1"):
        KSOM(1, 10, explore=-0.1)
    with pytest.raises(ConfigError, match=r"model.train_margin must be in \[0, 1\) \(normalised joint units\), got 1.0"):
        KSOM(1, 10, train_margin=1.0)


def test_ksom_theta_limit_keeps_theta_inside(plant, data40):
    """Without the limiter on Eq. (14) this run's theta_gamma leave the joint limits; with it they
    stay inside, some of them on a limit (the clip acted)."""
    u, th = data40
    out = {}
    for theta_limit in (True, False):
        lr = KSOM(1, u.shape[1], lattice=[2, 2, 2], **SCHED, a_init_scale=2.0, theta_limit=theta_limit,
                  train_margin=0.0, dtype=F64)
        lr.init_state([torch.Generator().manual_seed(7)])
        lr.fit(u, th, UnitPlant(plant, limiter=False))
        out[theta_limit] = lr.state["theta"]
    assert float(out[False].abs().max()) > 3.0  # 3.40 here
    assert float(out[True].abs().max()) <= 1.0 and bool((out[True].abs() >= 1 - 1e-9).any())


def test_lattice_window_counts():
    """Offsets within sqrt(2 sigma^2 ln(1/h_min)) of the winner, clipped to the lattice's extent."""
    lat = Lattice((7, 7, 7))
    h_min = 1e-16
    for sigma, expected in ((0.1, 1), (0.15, 7), (0.2, 19), (0.25, 27 + 6)):
        assert lat.window(sigma, h_min).shape[0] == expected, sigma
    index, inside, d2 = lat.neighbours(torch.tensor([0, 171]), lat.window(0.2, h_min))  # a corner, the centre
    assert int(inside[0].sum()) == 7 and int(inside[1].sum()) == 19
    assert torch.equal(index[0][~inside[0]], torch.zeros(12, dtype=torch.long))  # masked: the winner itself
    h = torch.exp(-d2 / (2 * 0.2 ** 2)) * inside[1]
    full = lat.neighbourhood(torch.tensor(171), 0.2)
    assert torch.allclose(full[index[1]], h, rtol=0, atol=1e-7) and abs(full.sum() - h.sum()) < 1e-15


def test_lattice_neighbour_jumps_hand_worked():
    """A 2 x 3 x 2 lattice has 6 + 8 + 6 = 20 neighbour pairs; values equal to 2 * the lattice
    coordinates jump by exactly 2 on each; lifting one corner neuron by 5 along a new axis makes its
    3 pairs jump by sqrt(2^2 + 5^2) and leaves the other 17 at 2."""
    lat = Lattice((2, 3, 2), dtype=torch.float64)
    values = torch.cat([2 * lat.coords, torch.zeros(lat.size, 1, dtype=torch.float64)], dim=-1)  # [12, 4]
    jumps = lat.neighbour_jumps(values)
    assert jumps.shape == (20,) and torch.allclose(jumps, torch.full_like(jumps, 2.0))
    folded = values.clone()
    folded[0, 3] = 5.0  # neuron (0, 0, 0): neighbours (1,0,0), (0,1,0), (0,0,1)
    batch = lat.neighbour_jumps(torch.stack([values, folded]))  # [2 seeds, 20]
    assert torch.equal(batch[0], jumps)
    assert int((batch[1] > 2.5).sum()) == 3 and torch.allclose(batch[1].max(), torch.tensor(math.sqrt(29.0), dtype=torch.float64))


def test_ksom_limiter_changes_result(plant, data40):
    u, th = data40
    out = []
    for limiter in (True, False):
        learner = KSOM(1, u.shape[1], lattice=[2, 2, 2], **SCHED, a_init_scale=0.5, dtype=F64)
        learner.init_state([torch.Generator().manual_seed(7)])
        learner.fit(u, th, UnitPlant(plant, limiter=limiter))
        out.append(learner.state["A"])
    assert (out[0] - out[1]).abs().max() > 1e-6


# ------------------------------------------------------------------------------------ 2. SubclusterSOM
SC_SCHED = {"eta_w": [0.5, 0.1], "eta_t": [0.6, 0.3], "eta_a": [0.9, 0.5], "sigma": [1.0, 0.3]}


def _run_sc(plant, u, th, limiter=True, a_init="nearest", capacity=48, K=0.3, sigma_sub=1.0, seed=5):
    learner = SubclusterSOM(1, u.shape[1], lattice=[2, 2, 2], **SC_SCHED, K=K, sigma_sub=sigma_sub,
                            capacity=capacity, a_init=a_init, a_init_scale=0.5, dtype=F64)
    learner.init_state([torch.Generator().manual_seed(seed)])
    init = {k: _np(v[0]).copy() for k, v in learner.state.items()}
    learner.fit(u, th, UnitPlant(plant, limiter=limiter))
    return learner, init


def _compare_bank(learner, w_ref, bank_ref, s=0):
    st = learner.state
    assert _maxdiff(_np(st["w"][s]), w_ref) <= TOL
    counts = _np(st["count"][s]).tolist()
    assert counts == [len(b) for b in bank_ref]
    for g, subs in enumerate(bank_ref):
        for j, (c, Aj) in enumerate(subs):
            assert _maxdiff(_np(st["theta"][s, g, j]), c) <= TOL, (g, j)
            assert _maxdiff(_np(st["A"][s, g, j]), Aj) <= TOL, (g, j)
        # dead slots hold nothing
        assert int(torch.count_nonzero(st["theta"][s, g, len(subs):])) == 0
        assert int(torch.count_nonzero(st["A"][s, g, len(subs):])) == 0


@pytest.mark.parametrize("limiter,a_init", [(True, "nearest"), (False, "nearest"), (True, "random")])
def test_subcluster_matches_per_sample_reference(plant, data_pairs, limiter, a_init):
    u, th = data_pairs
    K, sigma_sub = 0.3, 1.0
    learner, init = _run_sc(plant, u, th, limiter=limiter, a_init=a_init, K=K, sigma_sub=sigma_sub)
    up = UnitPlant(plant, limiter=limiter)
    w_ref, bank_ref, stats = subcluster_reference(init["w"], init["A0"], _np(u[0]), _np(th[0]), (2, 2, 2),
                                                  SC_SCHED, u.shape[1], K, sigma_sub, a_init, NpPlant(up))
    # the data exercise Case I, II(b) (with several sub-clusters, so h_beta_j matters) and II(c)
    assert stats["create"] > 8 and stats["update"] > 3 and stats["update_multi"] > 0, stats
    _compare_bank(learner, w_ref, bank_ref)


def test_subcluster_growth_keeps_data(plant, data_pairs):
    """capacity 2 must grow during fit; the result equals the large-capacity run."""
    u, th = data_pairs
    small, _ = _run_sc(plant, u, th, capacity=2)
    big, _ = _run_sc(plant, u, th, capacity=48)
    assert small.capacity > 2
    assert int(small.state["count"].max()) > 2  # the growth was needed
    assert torch.equal(small.state["count"], big.state["count"])
    assert torch.allclose(small.state["w"], big.state["w"], rtol=0, atol=1e-12)
    C = min(small.capacity, big.capacity)
    for k in ("theta", "A"):
        torch.testing.assert_close(small.state[k][:, :, :C], big.state[k][:, :, :C], rtol=0, atol=1e-12)
        for lr in (small, big):
            assert int(torch.count_nonzero(lr.state[k][:, :, C:])) == 0
    torch.testing.assert_close(small.state["A0"], big.state["A0"], rtol=0, atol=0)


def test_slot_pack_rows_by_hand():
    """SlotPack.build: widths [3, 1, 2] (counts [2, 0, 1]) in 8 rows: seed 0 rows 0-2, seed 1 row
    3, seed 2 rows 4-5; the 2 pad rows hold the fewest-count seed's (1) empty slot count + 1 = 1."""
    from vmc_torch.learners.sc_paper import SlotPack

    count = torch.tensor([2, 0, 1])
    pack = SlotPack.build(count + 1, count, 8)
    assert pack.offset.tolist() == [0, 3, 4]
    assert pack.seed.tolist() == [0, 0, 0, 1, 2, 2, 1, 1]
    assert pack.slot.tolist() == [0, 1, 2, 0, 0, 1, 1, 1]
    assert pack.row(torch.tensor([1, 0, 1])).tolist() == [1, 3, 5]


@pytest.mark.parametrize("name", ["sc_paper", "sc"])
def test_step_packed_to_the_next_winners_slots_changes_nothing(plant, name, monkeypatch):
    """On a CPU each step works only on the slots its winners can use, packed one row each: the
    step before looked ahead to this sample's winners (their counts + 1, summed over the seeds,
    rounded up to pack_step). The state is bit for bit that of steps on every seed's whole window,
    every packed step had a row for each slot it needed, and most steps had fewer rows."""
    import vmc_torch.learners.sc_paper as sc_paper

    assert not build_learner(name, 1, n := 800, plant.n_joints, "cpu", F64).looks_ahead()  # below LOOKAHEAD_MIN_SEEDS
    monkeypatch.setattr(sc_paper, "LOOKAHEAD_MIN_SEEDS", 2)
    monkeypatch.setattr(SubclusterSOM, "PACK_STEP", 16)  # 2 seeds' windows are small
    S = 2
    seeds = list(range(S))
    theta, _, u = make_training_data(plant, seeds, n)
    U, TH = plant.normaliser.u_to_unit(u), plant.normaliser.theta_to_unit(theta)
    states, used = [], []
    for look in (True, False):
        lr = build_learner(name, S, n, plant.n_joints, "cpu", F64, lattice=[3, 3, 3])
        lr.init_state(seed_generators(seeds, "cpu", 0))
        assert lr.looks_ahead()  # on a CPU
        if not look:
            lr.looks_ahead = lambda: False
        rows, step = [], lr.step

        def spy(t, u_t, theta_t, plant_, lr=lr, rows=rows, step=step, **kw):
            N = lr.state["count"][lr.seeds, lr.winner(u_t.unsqueeze(1))[:, 0]]  # this step's winners' counts
            rows.append((lr.step_rows, S * lr.slots, int((N + 1).sum())))
            return step(t, u_t, theta_t, plant_, **kw)

        lr.step = spy
        lr.fit(U, TH, UnitPlant(plant, limiter=lr.limiter), streams=draw_streams(lr, seeds, n))
        states.append(lr.state)
        used.append(rows)
    assert states[0].keys() == states[1].keys()
    for k in states[0]:
        assert torch.equal(states[0][k], states[1][k]), k
    assert all(p is None or need <= p < whole for p, whole, need in used[0])
    assert all(p is None for p, _, _ in used[1])
    packed = sum(p is not None for p, _, _ in used[0])
    assert packed > n // 2, f"only {packed} of {n} steps were packed"
    assert len({p for p, _, _ in used[0]}) > 3  # several pack sizes met
    assert any(p is not None and p > need for p, _, need in used[0])  # pad rows were written back


def test_pack_rows_grow_with_the_seeds(plant):
    """A packed step's rows are rounded up to PACK_STEP (64) per PACK_SEEDS (10) seeds: 10 seeds
    needing 200 rows take 256, 50 seeds needing 1,000 take 1,280 (not 1,024), and a pack as large
    as every seed's whole window is no pack."""
    for S, need, rows in ((10, 200, 256), (11, 200, 256), (50, 1000, 1280), (50, 1281, 1600), (50, 10, 320)):
        lr = build_learner("sc_paper", S, 100, plant.n_joints, "cpu", F64, lattice=[3, 3, 3])
        lr.next_window(torch.tensor(need))
        assert lr.ahead == rows, (S, need, lr.ahead)
    lr.next_window(torch.tensor(50 * lr.slots - 10))  # 50 x 48 slots: the pack would hold them all
    assert lr.ahead is None


def test_subcluster_grow_pads_only():
    learner = SubclusterSOM(2, 10, lattice=[2, 2, 2], **SC_SCHED, capacity=3, dtype=F64)
    learner.init_state([torch.Generator().manual_seed(s) for s in (0, 1)])
    g = torch.Generator().manual_seed(3)
    learner.state["theta"] = torch.rand(learner.state["theta"].shape, generator=g, dtype=F64)
    learner.state["A"] = torch.rand(learner.state["A"].shape, generator=g, dtype=F64)
    before = {k: v.clone() for k, v in learner.state.items()}
    learner.grow(7)
    assert learner.capacity == 7 and learner.state["theta"].shape[2] == 7 and learner.state["A"].shape[2] == 7
    for k in ("theta", "A"):
        assert torch.equal(learner.state[k][:, :, :3], before[k])
        assert torch.count_nonzero(learner.state[k][:, :, 3:]) == 0
    learner.grow(5)  # never shrinks
    assert learner.capacity == 7


def test_join_seeds_takes_the_shards_tensors_without_changing_them(plant):
    """join_seeds hands the shards' states over uncopied (load_state_dict(copy=False): the same
    storage) and still leaves them as they were: the smaller bank is padded into new tensors and
    the joined learner's state is torch.cat's own (its first seeds equal the grown shard, bit for
    bit); the default load copies."""
    shards = []
    for seeds, capacity in (([0, 1], 3), ([2], 5)):
        lr = SubclusterSOM(len(seeds), 10, lattice=[2, 2, 2], **SC_SCHED, capacity=capacity, dtype=F64)
        lr.init_state(seed_generators(seeds, "cpu", 0))
        lr.state["theta"] = torch.rand(lr.state["theta"].shape, generator=torch.Generator().manual_seed(seeds[0]),
                                       dtype=F64)
        shards.append(lr.state_dict())
    before = [{k: v.clone() for k, v in st.items()} for st in shards]
    model = {"name": "sc_paper", "lattice": [2, 2, 2], **SC_SCHED, "capacity": 3}
    joined = join_seeds(plant, model, 10, [[0, 1], [2]], shards)
    assert joined.n_seeds == 3 and joined.capacity == 5
    for st, old in zip(shards, before):
        assert all(torch.equal(st[k], old[k]) for k in old)
        assert all(joined.state[k].data_ptr() != st[k].data_ptr() for k in st)
    assert torch.equal(joined.state["theta"][:2, :, :3], before[0]["theta"])
    assert torch.count_nonzero(joined.state["theta"][:2, :, 3:]) == 0
    assert torch.equal(joined.state["theta"][2:], before[1]["theta"])
    taken = SubclusterSOM(1, 10, lattice=[2, 2, 2], **SC_SCHED, capacity=5, dtype=F64)
    taken.load_state_dict(shards[1], copy=False)
    assert taken.state["theta"].data_ptr() == shards[1]["theta"].data_ptr()
    taken.load_state_dict(shards[1])
    assert taken.state["theta"].data_ptr() != shards[1]["theta"].data_ptr()
    assert torch.equal(taken.state["theta"], shards[1]["theta"])


# ------------------------------------------------------------------------------------ 3. K threshold
def test_subcluster_k_threshold_hand_made(plant):
    """Neuron 0 always wins (u_t = w_0, the others far away); constant eta_t = 0.5; K = 0.5."""
    K, eta_t, sigma_sub = 0.5, 0.5, 1.0
    sched, n_sched = dict({"eta_w": [1e-9, 1e-9], "eta_t": [eta_t, eta_t], "eta_a": [0.5, 0.5], "sigma": [1.0, 1.0]}, schedule="constant"), 100
    lr = SubclusterSOM(1, n_sched, lattice=[2, 2, 2], **sched, K=K, sigma_sub=sigma_sub, capacity=16, dtype=F64)
    lr.init_state([torch.Generator().manual_seed(0)])
    u0 = torch.tensor([0.1, -0.2, 0.15, -0.1], dtype=F64)
    lr.state["w"][0] = u0 + 10.0
    lr.state["w"][0, 0] = u0
    up = UnitPlant(plant, limiter=True)

    def e(*vals):
        v = torch.zeros(6, dtype=F64)
        v[: len(vals)] = torch.tensor(vals, dtype=F64)
        return v

    def step(theta, t):
        lr.train_step(torch.tensor(float(t), dtype=F64), u0.view(1, 4), theta.view(1, 6), up)
        assert torch.equal(lr.state["w"][0, 0], u0)
        assert int(lr.state["count"][0, 1:].sum()) == 0  # only neuron 0 ever won
        return int(lr.state["count"][0, 0]), lr.state["theta"][0, 0].clone()

    n, c = step(e(0.0), 0)  # Case I
    assert n == 1 and torch.equal(c[0], e(0.0))
    n, c = step(e(0.25), 1)  # d = 0.25 < K: update, centre -> 0 + 0.5 * 0.25
    assert n == 1 and torch.equal(c[0], e(0.125))
    n, c = step(e(0.625), 2)  # d = 0.5 == K exactly: documented choice, create
    assert n == 2 and torch.equal(c[0], e(0.125)) and torch.equal(c[1], e(0.625))
    n, c = step(e(-1.0), 3)  # d = 1.125 > K: create
    assert n == 3 and torch.equal(c[2], e(-1.0))
    # d to centre 1 = 0.25 < K: beta = 1; Eq. (22) moves every centre by eta_t h_beta_j
    x = e(0.625, 0.25)
    old = c.clone()
    n, c = step(x, 4)
    assert n == 3
    hb = [math.exp(-((1 - j) ** 2) / (2 * sigma_sub ** 2)) for j in range(3)]
    for j in range(3):
        expect = old[j] + eta_t * hb[j] * (x - old[j])
        torch.testing.assert_close(c[j], expect, rtol=0, atol=1e-15)
    # just below / just above K around the (moved) centre 1
    centre1 = c[1].clone()
    n, c2 = step(centre1 + e(K - 1e-9), 5)
    assert n == 3
    torch.testing.assert_close(c2[1], centre1 + eta_t * e(K - 1e-9), rtol=0, atol=1e-15)
    centre1 = c2[1].clone()
    n, c3 = step(centre1 + e(0, 0, 0, 0, 0, K + 1e-9), 6)
    assert n == 4
    torch.testing.assert_close(c3[:3], c2[:3], rtol=0, atol=0)  # creation moves no old centre
    torch.testing.assert_close(c3[3], centre1 + e(0, 0, 0, 0, 0, K + 1e-9), rtol=0, atol=0)


# ------------------------------------------------------------------------------------ 4./5. seeds
def _model_cfg(name):
    base = dict(lattice=[3, 3, 3], schedule="exponential", eta_w=[1.0, 0.1], eta_t=[0.5, 0.3],
                eta_a=[0.9, 0.5], sigma=[2.0, 0.5], a_init_scale=0.1)
    if name == "ksom":
        return base
    return dict(K=1.0, sigma_sub=0.5, capacity=8, a_init="nearest", **base)


N_SEEDRUN = 150


def _unit_data(plant, seeds):
    theta, _, u = make_training_data(plant, seeds, N_SEEDRUN)
    norm = plant.normaliser
    return norm.u_to_unit(u), norm.theta_to_unit(theta)


def _train(plant, name, seeds, data):
    u, th = data
    lr = build_learner(name, len(seeds), N_SEEDRUN, plant.n_joints, "cpu", F64, **_model_cfg(name))
    lr.init_state(seed_generators(seeds, "cpu", 0))
    lr.fit(u, th, UnitPlant(plant, limiter=True))
    return lr


@pytest.fixture(scope="module")
def seed_data(plant):
    """Each seed's data stream, drawn batched (seeds 0, 1, 2); seed 2 drawn again on its own (each draw
    costs ~1 s, so seeds 0 and 1 reuse their batched slice: the S=1 *learners* are still separate)."""
    ub, tb = _unit_data(plant, [0, 1, 2])
    alone = _unit_data(plant, [2])
    single = [(ub[:1].clone(), tb[:1].clone()), (ub[1:2].clone(), tb[1:2].clone()), alone]
    return {"batched": (ub, tb), "single": single, "alone": alone}


@pytest.fixture(scope="module")
def seed_runs(plant, seed_data):
    out = {}
    for name in ("ksom", "sc_paper"):
        out[name] = {"batched": _train(plant, name, [0, 1, 2], seed_data["batched"]),
                     "single": [_train(plant, name, [s], seed_data["single"][s]) for s in (0, 1, 2)]}
    return out


def _padded(lr, C):
    if isinstance(lr, SubclusterSOM):
        lr.grow(C)
    return lr.state


def test_batched_data_equal_separate_data(seed_data):
    """Seed 2's stream does not depend on the seeds drawn before it (own generator, stream 1)."""
    ub, tb = seed_data["batched"]
    assert ub.shape == (3, N_SEEDRUN, 4) and tb.shape == (3, N_SEEDRUN, 6)
    us, ts = seed_data["alone"]
    assert torch.equal(ub[2], us[0]) and torch.equal(tb[2], ts[0])
    assert not torch.equal(ub[0], ub[1]) and not torch.equal(tb[1], tb[2])


@pytest.mark.parametrize("name", ["ksom", "sc_paper"])
def test_batched_seeds_equal_separate_runs(seed_runs, name):
    batched, singles = seed_runs[name]["batched"], seed_runs[name]["single"]
    C = max([getattr(x, "capacity", 0) for x in [batched] + singles])
    sb = _padded(batched, C)
    for s, single in enumerate(singles):
        ss = _padded(single, C)
        assert set(ss) == set(sb)
        for k in sb:
            if k == "count":
                assert torch.equal(sb[k][s], ss[k][0])
            else:
                torch.testing.assert_close(sb[k][s], ss[k][0], rtol=0, atol=TOL, msg=f"{name} {k} seed {s}")
    if name == "sc_paper":
        assert int(sb["count"].max()) > 1  # several sub-clusters per neuron were made


@pytest.mark.parametrize("name", ["ksom", "sc_paper"])
def test_determinism(plant, seed_data, seed_runs, name):
    again = _train(plant, name, [0], seed_data["single"][0])
    first = seed_runs[name]["single"][0]
    C = max(getattr(again, "capacity", 0), getattr(first, "capacity", 0))
    a, b = _padded(again, C), _padded(first, C)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    other = seed_runs[name]["single"][1].state
    assert not torch.equal(first.state["w"], other["w"])
    key = "theta" if name == "ksom" else "A0"
    assert not torch.equal(first.state[key], other[key])


# ------------------------------------------------------------------------------------ 6. criteria
def _hand_candidates():
    """Two targets, 4 slots each: slots 0-2 live, slot 3 dead but 'best' under every criterion."""
    g = torch.Generator().manual_seed(11)
    theta_c = torch.tensor([[0.4, -0.2, 0.1, 0.0, 0.3, -0.5]], dtype=F64).expand(2, 6).clone()
    theta_c[1] = torch.tensor([-0.6, 0.6, 0.2, -0.3, 0.0, 0.4])
    centres = torch.empty(2, 4, 6, dtype=F64)
    centres[:, 0] = torch.tensor([0.9, 0.9, -0.9, 0.8, 0.7, 0.6])  # large norm
    centres[:, 1] = torch.tensor([0.1, -0.1, 0.1, 0.05, 0.0, -0.1])  # smallest live norm
    centres[:, 2] = torch.tensor([0.45, -0.25, 0.1, 0.05, 0.3, -0.45])  # near theta_c[0]
    centres[1, 0] = torch.tensor([-0.55, 0.65, 0.2, -0.3, 0.05, 0.4])  # near theta_c[1]
    centres[:, 3] = theta_c  # dead: zero distance to theta_c (the 'ma' check zeroes it instead)
    A = torch.randn(2, 4, 6, 4, generator=g, dtype=F64)
    A[0, 0] = 0.0
    A[0, 0, :4, :4] = torch.diag(torch.tensor([1.0, 1.1, 1.2, 1.3], dtype=F64))  # cond 1.3: best live (t=0)
    A[1, 2] = 0.0
    A[1, 2, :4, :4] = torch.diag(torch.tensor([2.0, 2.0, 2.0, 2.1], dtype=F64))  # cond 1.05 (t=1)
    A[:, 3] = 0.0
    A[:, 3, :4, :4] = torch.eye(4, dtype=F64)  # cond 1: dead
    mask = torch.tensor([True, True, True, False]).expand(2, 4)
    return centres, A, mask, theta_c


def test_condition_number_matches_numpy():
    centres, A, mask, _ = _hand_candidates()
    cond = condition_number(A)
    ref = np.array([[np.linalg.cond(_np(A[t, j])) for j in range(4)] for t in range(2)])
    np.testing.assert_allclose(_np(cond), ref, rtol=1e-10)


def test_cond_cache_follows_training(plant, data_pairs):
    """cond(A) is cached for criterion mc; a training step (which changes only the state) and fit
    drop the cache host-side, so cond() after them is that of the A they left, not the cached one."""
    u, th = data_pairs
    lr, _ = _run_sc(plant, u[:, :40], th[:, :40])
    up = UnitPlant(plant, limiter=True)
    before = lr.cond().clone()
    lr.fit(u[:, 40:], th[:, 40:], up, t_offset=40)
    assert not torch.equal(lr.cond(), before)
    np.testing.assert_allclose(_np(lr.cond()), _np(condition_number(lr.state["A"])), rtol=1e-12)
    cached = lr.cond().clone()
    lr.train_step(59, u[:, 59], th[:, 59], up)
    assert not torch.equal(lr.cond(), cached)
    np.testing.assert_allclose(_np(lr.cond()), _np(condition_number(lr.state["A"])), rtol=1e-12)


def test_criteria_pick_expected_live_slot():
    centres, A, mask, theta_c = _hand_candidates()
    cond = condition_number(A)
    c = Candidates(centres, centres, A, mask, cond, theta_c)
    C, T = centres.shape[1], centres.shape[0]
    npc, npt, npA = _np(centres), _np(theta_c), _np(A)
    live = [j for j in range(C) if mask[0, j]]
    exp_la = [min(live, key=lambda j: np.linalg.norm(npc[t, j] - npt[t])) for t in range(T)]
    exp_ma = [min(live, key=lambda j: np.linalg.norm(npc[t, j])) for t in range(T)]
    exp_mc = [min(live, key=lambda j: np.linalg.cond(npA[t, j])) for t in range(T)]
    assert exp_la == [2, 0] and exp_ma == [1, 1] and exp_mc == [0, 2]  # the hand-made design
    assert choose(c, "la").tolist() == exp_la
    assert choose(c, "ma").tolist() == exp_ma
    assert choose(c, "mc").tolist() == exp_mc
    # the dead slot would win every criterion if it were live
    everything = torch.ones_like(mask)
    assert choose(Candidates(centres, centres, A, everything, cond, theta_c), "la").tolist() == [3, 3]
    assert choose(Candidates(centres, centres, A, everything, cond, theta_c), "mc").tolist() == [3, 3]
    zeroed = centres.clone()
    zeroed[:, 3] = 0.0
    assert choose(Candidates(zeroed, zeroed, A, mask, cond, theta_c), "ma").tolist() == exp_ma
    assert choose(Candidates(zeroed, zeroed, A, everything, cond, theta_c), "ma").tolist() == [3, 3]
    # a user callable: largest first joint among the live slots
    pick = choose(c, lambda cc: -cc.theta_centre[..., 0])
    assert pick.tolist() == [0, 2]
    with pytest.raises(ConfigError):
        choose(c, "nope")
    with pytest.raises(ConfigError):
        choose(Candidates(centres, centres, A, mask, cond, None), "la")


def test_subcluster_query_uses_criteria_on_hand_bank():
    """The same hand-made bank inside a SubclusterSOM: query returns the chosen slot's Eq. (27)."""
    centres, A, mask, theta_c = _hand_candidates()
    lr = SubclusterSOM(1, 10, lattice=[2, 2, 2], **SC_SCHED, capacity=4, dtype=F64)
    lr.init_state([torch.Generator().manual_seed(0)])
    w = torch.full((8, 4), 5.0, dtype=F64)
    w[3] = torch.tensor([0.1, 0.2, -0.1, 0.0])
    w[5] = torch.tensor([0.0, 0.0, 0.0, 0.0])  # nearer to both targets but dead (count 0)
    lr.state["w"] = w.unsqueeze(0)
    lr.state["theta"][0, 3] = centres[0]
    lr.state["A"][0, 3] = A[0]
    lr.state["count"][0, 3] = 3
    lr._cond = None
    u = torch.tensor([[[0.0, 0.0, 0.0, 0.0], [0.02, 0.0, 0.0, 0.0]]], dtype=F64)  # [1, 2, 4]
    tc = theta_c[:1].expand(2, 6).unsqueeze(0)
    for crit, j in (("la", 2), ("ma", 1), ("mc", 0), (lambda cc: -cc.theta_centre[..., 0], 0)):
        theta0, A_out = lr.query(u, crit, tc)
        for t in range(2):
            expect = centres[0, j] + A[0, j] @ (u[0, t] - w[3])  # Eq. (27)
            torch.testing.assert_close(theta0[0, t], expect, rtol=0, atol=1e-12)
            torch.testing.assert_close(A_out[0, t], A[0, j], rtol=0, atol=0)


# ------------------------------------------------------------------------------------ 7. reach loop
def _jacobian_setup(plant):
    up = UnitPlant(plant, limiter=True)
    g = torch.Generator().manual_seed(21)
    theta, _, _ = plant.sample_workspace(1, generator=g, chunk=4096)
    th_star = plant.normaliser.theta_to_unit(theta[0]).clamp(-0.8, 0.8)
    u_star, _ = up.observe(th_star)
    J = torch.autograd.functional.jacobian(lambda a: up.observe(a)[0], th_star)  # [4, 6]
    A = torch.linalg.pinv(J)  # [6, 4]
    delta = 0.04 * torch.randn(6, generator=g, dtype=F64)
    target, _ = up.observe(th_star + delta)
    return up, th_star, u_star, A, target


def _reach_learner(name, th_star, u_star, A):
    if name == "ksom":
        sched, n_sched = {"eta_w": [0.1, 0.1], "eta_t": [0.1, 0.1], "eta_a": [0.1, 0.1], "sigma": [1.0, 0.01]}, 10
        lr = KSOM(1, n_sched, lattice=[2, 2, 2], **sched, dtype=F64)
        lr.init_state([torch.Generator().manual_seed(0)])
        lr.state["w"][0] = u_star + 3.0
        lr.state["w"][0, 0] = u_star
        lr.state["theta"][0, 0] = th_star
        lr.state["A"][0, 0] = A
    else:
        lr = SubclusterSOM(1, 10, lattice=[2, 2, 2], **SC_SCHED, capacity=4, dtype=F64)
        lr.init_state([torch.Generator().manual_seed(0)])
        lr.state["w"][0] = u_star + 3.0
        lr.state["w"][0, 0] = u_star
        lr.state["theta"][0, 0, 0] = th_star
        lr.state["A"][0, 0, 0] = A
        lr.state["count"][0, 0] = 1
    return lr


@pytest.mark.parametrize("name", ["ksom", "sc_paper"])
def test_reach_converges_with_exact_jacobian(plant, name):
    up, th_star, u_star, A, target = _jacobian_setup(plant)
    lr = _reach_learner(name, th_star, u_star, A)
    u = target.view(1, 1, 4)
    res = lr.reach(u, up, "la", th_star.view(1, 1, 6), fine_steps=3)
    assert res.theta.shape == (4, 1, 1, 6) and res.v.shape == (4, 1, 1, 4) and res.x.shape == (4, 1, 1, 3)
    # the coarse move is Eq. (27) / (7) with the winner's exact linear map
    torch.testing.assert_close(res.theta[0, 0, 0], th_star + A @ (target - u_star), rtol=0, atol=1e-9)
    u_half = plant.normaliser.u_half
    err_px = ((res.v - u) * u_half).norm(dim=-1)[:, 0, 0]
    start_px = float(((u_star - target) * u_half).norm())
    assert start_px > 5.0  # a real move
    assert err_px[0] < start_px
    assert err_px[3] < err_px[0] / 10, err_px.tolist()
    assert not res.outside.any()
    # each fine move is Eq. (28): theta_k = theta_{k-1} + A (u - v_{k-1})
    for k in range(1, 4):
        torch.testing.assert_close(res.theta[k, 0, 0], res.theta[k - 1, 0, 0] + A @ (target - res.v[k - 1, 0, 0]),
                                   rtol=0, atol=1e-12)
    # x is where the arm went
    torch.testing.assert_close(res.x[0, 0, 0], plant.position(plant.normaliser.theta_from_unit(res.theta[0, 0, 0])))


def test_unit_plant_command_limits(plant):
    th = torch.tensor([[0.5, -0.2, 0.0, 0.9, -1.0, 1.0], [1.2, 0.0, 0.0, 0.0, 0.0, -3.0]], dtype=F64)
    out, outside = UnitPlant(plant, limiter=True).command(th)
    assert outside.tolist() == [False, True]
    assert torch.equal(out[0], th[0])
    assert torch.equal(out[1], torch.tensor([1.0, 0, 0, 0, 0, -1.0], dtype=F64))
    out, outside = UnitPlant(plant, limiter=False).command(th)
    assert outside.tolist() == [False, True] and torch.equal(out, th)


@pytest.mark.parametrize("limiter", [True, False])
def test_reach_outside_flag_and_limiter(plant, limiter):
    up0, th_star, u_star, A, target = _jacobian_setup(plant)
    up = UnitPlant(plant, limiter=limiter)
    far = th_star.clone()
    far[0] = 1.5  # the network's coarse answer is beyond the limit of joint 1
    lr = _reach_learner("sc_paper", far, u_star, 30.0 * A)  # and a huge gain so the fine moves overshoot
    u = torch.stack([target, u_star]).view(1, 2, 4)
    res = lr.reach(u, up, "ma", None, fine_steps=3)
    assert bool(res.outside[0, 0, 0]) and bool(res.outside[0, 0, 1])
    if limiter:
        assert float(res.theta.abs().max()) <= 1.0
        assert float(res.theta[0, 0, 1, 0]) == 1.0
    else:
        assert float(res.theta[0, 0, 1, 0]) == 1.5
        assert float(res.theta.abs().max()) > 1.0
    # outside is exactly "some joint of the network's output beyond the limits"
    theta0, A_q = lr.query(u, "ma", None)
    assert torch.equal(res.outside[0], (theta0.abs() > 1).any(-1))
    with pytest.raises(ConfigError):
        lr.reach(u, up, "ma", None, fine_steps=-1)
    assert lr.reach(u, up, "ma", None, fine_steps=0).theta.shape[0] == 1
