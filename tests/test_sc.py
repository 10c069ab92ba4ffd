"""Tests for vmc_torch's own redundancy-preserving SOM (`model=sc`, vmc_torch/learners/sc.py):
the image anchors (Eq. 23), the RLS Jacobians with forgetting (Eq. 26), the exploration stream
(Eq. 24), min_moves / limit_aware candidate selection (§4.4), and the limit-aware, backtracking
reach loop (Eq. 28).  Fast: float64, tiny lattices, a few hundred steps at most.
"""

import numpy as np
import pytest
import torch

from vmc_torch.errors import ConfigError
from vmc_torch.learners import RedundantSOM, UnitPlant, build_learner
from vmc_torch.criteria import choose
from vmc_torch.learners.base import broyden_update
from vmc_torch.learners.reach import free_step, step_into_limits
from vmc_torch.learners.sc import QUAD_SCALE, quad_features, quad_index, quad_jacobian, shift_quadratic
from vmc_torch.plant import Plant
from vmc_torch.pipeline import seed_generators

F64 = torch.float64
SCHED = {"eta_w": [0.5, 0.1], "eta_t": [0.6, 0.3], "eta_a": [0.9, 0.5], "sigma": [1.0, 0.3]}
# hand-made learners: every test-time refinement and the online anchor rule off, so each mechanism
# is checked against its own hand-worked reference (the defaults are SCOptions'); their banks are
# the linear RLS's (4 features, no err): the quadratic model has its own tests at the end
BARE = dict(forget=0.95, explore=0.02, max_cond_ratio=0.0, anchor_radius=0.0, online_anchor_eta=0.0, probe=0,
            quadratic=False, track_error=0.0, max_error_ratio=0.0)


# ------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def plant():
    return Plant.default(device="cpu", dtype=F64)


def _np(x):
    return x.detach().cpu().numpy()


def _sc_cfg(**over):
    """model=sc's options (SCOptions), shrunk for tests (3x3x3 lattice, softer spread) and overridden."""
    # the test-time refinements are tested on their own below; elsewhere they are off so each
    # mechanism is checked against its hand-worked reference
    cfg = dict(lattice=[3, 3, 3], sigma=[2.0, 0.5], max_cond_ratio=0.0, anchor_radius=0.0, broyden=False, probe=0)
    cfg.update(over)
    return cfg


def _unit_data(plant, seeds, n):
    """Each seed's own workspace stream (stream 1 of seed_generators, as train.py), unit coordinates:
    (u [S, n, 4], theta [S, n, 6]).  Small chunks: the same per-seed independence, much faster."""
    parts = [plant.sample_workspace(n, generator=g, chunk=4096) for g in seed_generators(seeds, "cpu", 1)]
    norm = plant.normaliser
    theta = torch.stack([p[0] for p in parts])
    u = torch.stack([p[2] for p in parts])
    return norm.u_to_unit(u), norm.theta_to_unit(theta)


def _streams(learner, seeds, n):
    """The learner's random streams drawn per seed (stream 2), stacked, as train.py does."""
    per = [learner.draw_streams(n, g) for g in seed_generators(seeds, "cpu", 2)]
    return {k: torch.stack([p[k] for p in per]) for k in per[0]}


def _train(plant, cfg, seeds, data):
    u, th = data
    n = u.shape[1]
    lr = build_learner("sc", len(seeds), n, plant.n_joints, "cpu", F64, **cfg)
    lr.init_state(seed_generators(seeds, "cpu", 0))
    lr.fit(u, th, UnitPlant(plant, limiter=lr.limiter), streams=_streams(lr, seeds, n))
    return lr


def _same_padded_state(a, sa, b, sb, atol, what=""):
    """Compare seed sa of learner a with seed sb of learner b after padding both to one capacity."""
    C = max(a.capacity, b.capacity)
    a.grow(C)
    b.grow(C)
    assert set(a.state) == set(b.state)
    for k in a.state:
        x, y = a.state[k][sa], b.state[k][sb]
        if x.is_floating_point():
            torch.testing.assert_close(x, y, rtol=0, atol=atol, msg=f"{what} {k}")
        else:
            assert torch.equal(x, y), f"{what} {k}"


# ------------------------------------------------------------------------------------ 1. step_into_limits
def _e(*vals, n=6):
    v = torch.zeros(n, dtype=F64)
    v[: len(vals)] = torch.tensor(vals, dtype=F64)
    return v


@pytest.mark.parametrize("theta,step,alpha", [
    (_e(0.5), _e(1.0), 0.5),  # room 0.5 along +: half the step
    (_e(0.5), _e(-3.0), 0.5),  # room 1.5 along -: 1.5 / 3
    (_e(-0.25), _e(-1.5), 0.5),  # room 0.75 along -
    (_e(0.0, 0.2), _e(0.3, -0.2), 1.0),  # already inside: the whole step
    (_e(0.7, -0.3), _e(0.0), 1.0),  # zero step
    (_e(0.5, -0.8, 0.0, 0.9), _e(1.0, -0.4, 0.1, 0.5), 0.2),  # min over joints: 0.5, 0.5, 1, 0.2
    (_e(1.0), _e(0.1), 0.0),  # at the limit, pushing out: no room
    (_e(1.0), _e(-0.1), 1.0),  # at the limit, pulling in: the whole step
    (_e(0.3), _e(1e-13), 1.0),  # below the 1e-12 guard: treated as zero
])
def test_step_into_limits_hand_worked(theta, step, alpha):
    got = step_into_limits(theta, step)
    assert got.shape == ()
    assert float(got) == pytest.approx(alpha, abs=1e-15)
    assert float((theta + got * step).abs().max()) <= 1 + 1e-15


def test_step_into_limits_batched_hits_the_limit():
    g = torch.Generator().manual_seed(3)
    theta = 1.8 * torch.rand(5, 7, 6, generator=g, dtype=F64) - 0.9
    step = 2.0 * torch.randn(5, 7, 6, generator=g, dtype=F64)
    alpha = step_into_limits(theta, step)
    assert alpha.shape == (5, 7)
    # the reference: per joint, the largest a with |theta + a step| <= 1, min over joints, clamp to 1
    th, st = _np(theta), _np(step)
    ref = np.ones((5, 7))
    for i in range(5):
        for j in range(7):
            for k in range(6):
                if st[i, j, k] > 0:
                    ref[i, j] = min(ref[i, j], (1 - th[i, j, k]) / st[i, j, k])
                elif st[i, j, k] < 0:
                    ref[i, j] = min(ref[i, j], (-1 - th[i, j, k]) / st[i, j, k])
    np.testing.assert_allclose(_np(alpha), ref, rtol=0, atol=1e-14)
    out = theta + alpha.unsqueeze(-1) * step
    assert float(out.abs().max()) <= 1 + 1e-12
    # where the step was scaled, some joint lands exactly on a limit
    scaled = alpha < 1
    assert int(scaled.sum()) > 5
    np.testing.assert_allclose(_np(out.abs().amax(-1)[scaled]), 1.0, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------ 2. RLS
def _hand_bank(lr, g, A0_scale=0.1):
    """S = 1, C = 2: slot 0 live, slot 1 dead; R = ridge I and Q = A R as at creation."""
    A0 = A0_scale * torch.randn(1, 2, 6, 4, generator=g, dtype=F64)
    R = lr.ridge * torch.eye(4, dtype=F64).expand(1, 2, 4, 4).clone()
    return {"theta": 0.3 * torch.randn(1, 2, 6, generator=g, dtype=F64), "A": A0.clone(),
            "v": 0.3 * torch.randn(1, 2, 4, generator=g, dtype=F64), "R": R, "Q": A0 @ R,
            "pairs": torch.zeros(1, 2, dtype=F64)}


def _feed(lr, bank, A_true, n, g, log):
    """n calls of learn_jacobians with exact pairs dtheta = A_true dv for slot 0 (coarse pair from the
    anchor, fine pair); log gets (dtheta, dv) of each call's pairs as learn_jacobians would see them."""
    live = torch.tensor([[True, False]])
    for _ in range(n):
        v0 = bank["v"] + 0.2 * torch.randn(1, 2, 4, generator=g, dtype=F64)
        v1 = v0 + 0.1 * torch.randn(1, 2, 4, generator=g, dtype=F64)
        theta0 = bank["theta"] + (A_true @ (v0 - bank["v"]).unsqueeze(-1)).squeeze(-1)
        theta1 = theta0 + (A_true @ (v1 - v0).unsqueeze(-1)).squeeze(-1)
        pairs = [(theta1 - theta0, v1 - v0)]
        if lr.anchor:
            pairs.append((theta0 - bank["theta"], v0 - bank["v"]))
        log.append([(_np(dth[0, 0]), _np(dv[0, 0])) for dth, dv in pairs])
        lr.learn_jacobians(bank, live, None, theta0, v0, theta1, v1, lr.schedules.values(torch.tensor(0.0, dtype=F64)))


def _wls(A0, ridge, forget, log):
    """Closed form: lam = forget ** pairs-per-call, weights lam^(n-k) on call k's pairs;
    R = ridge I + sum w dv dv^T, Q = lam^n A0 ridge + sum w dtheta dv^T, A = Q R^-1."""
    n = len(log)
    lam = forget ** len(log[0])
    R = ridge * np.eye(4)
    Q = lam ** n * A0 * ridge
    for k, pairs in enumerate(log, start=1):
        w = lam ** (n - k)
        for dth, dv in pairs:
            R = R + w * np.outer(dv, dv)
            Q = Q + w * np.outer(dth, dv)
    return Q @ np.linalg.inv(R)


def _rls_learner(anchor, forget, ridge=1e-9):
    return RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, capacity=2, dtype=F64,
                        **{**BARE, "anchor": anchor, "jacobian": "rls", "forget": forget, "ridge": ridge})


@pytest.mark.parametrize("anchor", [True, False])
@pytest.mark.parametrize("forget", [1.0, 0.95])
def test_rls_recovers_linear_map(anchor, forget):
    lr = _rls_learner(anchor, forget)
    g = torch.Generator().manual_seed(10)
    bank = _hand_bank(lr, g)
    dead = {k: v[:, 1].clone() for k, v in bank.items()}
    A0 = _np(bank["A"][0, 0]).copy()
    A_true = torch.randn(6, 4, generator=g, dtype=F64)
    log = []
    _feed(lr, bank, A_true, 12, g, log)
    per_call = 2 if anchor else 1
    torch.testing.assert_close(bank["A"][0, 0], A_true, rtol=0, atol=1e-6)
    np.testing.assert_allclose(_np(bank["A"][0, 0]), _wls(A0, lr.ridge, forget, log), rtol=0, atol=1e-9)
    assert float(bank["pairs"][0, 0]) == 12 * per_call
    for k, v in dead.items():  # the dead slot is left alone (R stays the ridge, so it is solvable)
        assert torch.equal(bank[k][:, 1], v), k
    # R, Q are the forgetting-weighted sums (R keeps exactly ridge I underneath)
    lam = forget ** per_call
    R_ref = lr.ridge * np.eye(4) + sum(lam ** (len(log) - k) * sum(np.outer(dv, dv) for _, dv in p)
                                       for k, p in enumerate(log, start=1))
    np.testing.assert_allclose(_np(bank["R"][0, 0]), R_ref, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("anchor", [True, False])
def test_rls_forgetting_tracks_a_new_map(anchor):
    """After switching A_true -> A_true2, forget = 0.95 follows within a few dozen pairs (the closed
    form weighted least squares), forget = 1 stays a mixture of both maps."""
    g0 = torch.Generator().manual_seed(4)
    A1 = torch.randn(6, 4, generator=g0, dtype=F64)
    A2 = A1 + torch.randn(6, 4, generator=g0, dtype=F64)
    gap = float((A1 - A2).norm())
    rel = {}
    for forget in (0.95, 1.0):
        lr = _rls_learner(anchor, forget, ridge=1e-6)
        g = torch.Generator().manual_seed(11)
        bank = _hand_bank(lr, g)
        A0 = _np(bank["A"][0, 0]).copy()
        log = []
        _feed(lr, bank, A1, 20, g, log)
        torch.testing.assert_close(bank["A"][0, 0], A1, rtol=0, atol=1e-4)
        n2 = 40 if anchor else 80  # 80 pairs either way
        _feed(lr, bank, A2, n2, g, log)
        np.testing.assert_allclose(_np(bank["A"][0, 0]), _wls(A0, lr.ridge, forget, log), rtol=0, atol=1e-8)
        rel[forget] = float((bank["A"][0, 0] - A2).norm()) / gap
    # 80 pairs after the switch, lambda^80 = 0.95^80 = 0.017: the old map's share is a few per cent
    assert rel[0.95] < 0.05, rel
    assert rel[1.0] > 0.1, rel


# ------------------------------------------------------------------------------------ 3. anchors
@pytest.mark.parametrize("rows_only", [False, True])
def test_anchor_reobserved_after_eq22_and_moves(plant, rows_only, monkeypatch):
    """Neuron 0 always wins (u_t near w_0, the others far); constant eta_t = 0.5; K = 0.5.
    rows_only: sigma_sub = 0.1 <= ONE_MOVED_SIGMA, so the step re-observes only Eq. (22)'s beta
    row; otherwise ONE_MOVED_SIGMA is put below it and the step observes every row (the same
    numbers: h for any other slot is below 1e-9)."""
    if not rows_only:
        monkeypatch.setattr("vmc_torch.learners.sc.ONE_MOVED_SIGMA", 0.05)
    sched, n_sched = dict({"eta_w": [1e-9, 1e-9], "eta_t": [0.5, 0.5], "eta_a": [0.5, 0.5], "sigma": [1.0, 1.0]}, schedule="constant"), 100
    lr = RedundantSOM(1, n_sched, lattice=[2, 2, 2], **sched, K=0.5, sigma_sub=0.1, capacity=16, dtype=F64,
                      **{**BARE, "explore": 0.0})
    lr.init_state([torch.Generator().manual_seed(0)])
    u0 = torch.tensor([0.1, -0.2, 0.15, -0.1], dtype=F64)
    lr.state["w"][0] = u0 + 10.0
    lr.state["w"][0, 0] = u0
    up = UnitPlant(plant, limiter=True)
    t = [0]

    def step(theta, du):
        u_t = (u0 + torch.tensor(du, dtype=F64)).view(1, 4)
        out = lr.train_step(float(t[0]), u_t, theta.view(1, 6), up)
        t[0] += 1
        assert int(lr.state["count"][0, 1:].sum()) == 0  # only neuron 0 ever won
        return float(out["robot_moves"][0]), u_t[0]

    def seen(j):
        return up.observe(lr.state["theta"][0, 0, j])[0]

    th_a = _e(0.3, -0.2, 0.1, 0.0, 0.2, -0.1)
    moves, u_t = step(th_a, [0.01, 0, 0, 0])  # Case I
    assert int(lr.state["count"][0, 0]) == 1 and moves == 2.0  # coarse + fine, no re-observation
    assert torch.equal(lr.state["v"][0, 0, 0], u_t)  # the anchor is where theta_t was seen: u_t
    assert float((u_t - seen(0)).norm()) > 0.05  # (u_t was not seen at theta_t: the check means something)

    moves, _ = step(th_a + _e(0.2), [0.0, 0.01, 0, 0])  # d = 0.2 < K: Eq. (22) moves centre 0
    torch.testing.assert_close(lr.state["theta"][0, 0, 0], th_a + _e(0.1), rtol=0, atol=1e-15)
    assert moves == 2 * 1 + 1
    torch.testing.assert_close(lr.state["v"][0, 0, 0], seen(0), rtol=0, atol=1e-12)

    th_b = _e(-0.4, 0.5, -0.3, 0.2, 0.0, 0.4)
    v_before = lr.state["v"][0, 0, 0].clone()
    moves, u_t = step(th_b, [0, 0, 0.02, 0])  # far from centre 0: Case II(c)
    assert int(lr.state["count"][0, 0]) == 2 and moves == 2 * 2
    assert torch.equal(lr.state["v"][0, 0, 1], u_t)
    assert torch.equal(lr.state["v"][0, 0, 0], v_before)

    moves, _ = step(th_b + _e(0, 0, 0.2), [0, 0, 0, 0.01])  # beta = 1; h for slot 0 = exp(-50): not moved
    assert moves == 2 * 2 + 1
    torch.testing.assert_close(lr.state["v"][0, 0, 1], seen(1), rtol=0, atol=1e-12)
    assert torch.equal(lr.state["v"][0, 0, 0], v_before)

    lr.sigma_sub = 1.0  # now Eq. (22) moves both centres: two re-observations
    moves, _ = step(th_b + _e(0, 0.1, 0.2), [0, 0, 0, 0])
    assert moves == 2 * 2 + 2
    for j in (0, 1):
        torch.testing.assert_close(lr.state["v"][0, 0, j], seen(j), rtol=0, atol=1e-12)
    assert float((lr.state["v"][0, 0, 0] - v_before).norm()) > 1e-6


# ------------------------------------------------------------------------------------ 4. seeds
N_SEEDRUN = 150


@pytest.fixture(scope="module")
def seed_runs(plant):
    cfg = _sc_cfg()
    seeds = [0, 1, 2]
    batched = _train(plant, cfg, seeds, _unit_data(plant, seeds, N_SEEDRUN))
    single = [_train(plant, cfg, [s], _unit_data(plant, [s], N_SEEDRUN)) for s in seeds]
    return {"cfg": cfg, "batched": batched, "single": single}


def test_explore_streams_per_seed(plant):
    lr = build_learner("sc", 3, 10, plant.n_joints, "cpu", F64, **_sc_cfg())
    st = _streams(lr, [0, 1, 2], 10)["explore"]
    assert st.shape == (3, 10, 6)
    alone = _streams(lr, [2], 10)["explore"]
    assert torch.equal(st[2], alone[0])  # seed 2's stream does not depend on the seeds before it
    assert not torch.equal(st[0], st[1])
    big = lr.draw_streams(20000, torch.Generator().manual_seed(0))["explore"]
    assert float(big.std()) == pytest.approx(lr.explore, rel=0.03)  # std = model.explore (normalised)
    assert lr.explore == RedundantSOM.Options().explore


def test_batched_seeds_equal_separate_runs(seed_runs):
    batched = seed_runs["batched"]
    for s, single in enumerate(seed_runs["single"]):
        _same_padded_state(batched, s, single, 0, atol=1e-6, what=f"seed {s}")
    st = batched.state
    assert {"v", "R", "Q", "pairs"} <= set(st)
    assert int(st["count"].max()) > 1 and float(st["pairs"].max()) > 10  # the run learnt something
    assert not torch.equal(st["A"][0], st["A"][1])


def test_same_seed_twice_identical(plant, seed_runs):
    again = _train(plant, seed_runs["cfg"], [1], _unit_data(plant, [1], N_SEEDRUN))
    first = seed_runs["single"][1]
    C = max(again.capacity, first.capacity)
    again.grow(C)
    first.grow(C)
    for k in first.state:
        assert torch.equal(again.state[k], first.state[k]), k


def test_explore_changes_training(plant):
    """The explore stream reaches the fine move: explore = 0 gives a different network."""
    data = _unit_data(plant, [0], 40)
    a = _train(plant, _sc_cfg(), [0], data)
    b = _train(plant, _sc_cfg(explore=0.0), [0], data)
    assert torch.equal(a.state["w"], b.state["w"])  # Eq. (13) does not see the arm
    assert float((a.state["A"] - b.state["A"]).abs().max()) > 1e-4


# ------------------------------------------------------------------------------------ 5. bank growth
def test_bank_growth_equals_large_capacity(plant):
    """capacity 2 grows (twice, the second time with live sub-clusters) and matches capacity 48:
    the padded R slots are ridge I, so the batched solve never sees a singular matrix."""
    data = _unit_data(plant, [0], 120)
    over = dict(lattice=[2, 2, 2], K=0.3)
    small = _train(plant, _sc_cfg(capacity=2, **over), [0], data)
    big = _train(plant, _sc_cfg(capacity=48, **over), [0], data)
    assert small.capacity > 16  # 2 -> 16 at the first check, then again with live data
    assert int(small.state["count"].max()) > 8
    C = min(small.capacity, big.capacity)
    for k in small.state:
        a, b = small.state[k], big.state[k]
        if k in small.BANK:
            torch.testing.assert_close(a[:, :, :C], b[:, :, :C], rtol=0, atol=1e-12, msg=k)
        else:
            torch.testing.assert_close(a, b, rtol=0, atol=1e-12, msg=k)
    F = small.n_features  # 14: the quadratic RLS (default)
    for lr in (small, big):
        dead = torch.arange(lr.capacity) >= lr.state["count"].unsqueeze(-1)  # [S, L, C]
        assert torch.equal(lr.state["R"][dead], lr._ridge_eye(int(dead.sum()), n=F))
        for k in ("theta", "A", "Q", "v", "pairs"):
            assert int(torch.count_nonzero(lr.state[k][dead])) == 0, k


# ------------------------------------------------------------------------------------ 6. candidates
def _hand_sc(**kw):
    """Neuron 3 holds 3 live sub-clusters (slot 3 dead) and is the only live neuron near u."""
    lr = RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, capacity=4, dtype=F64, **{**BARE, **kw})
    lr.init_state([torch.Generator().manual_seed(0)])
    w = torch.full((8, 4), 5.0, dtype=F64)
    w[3] = torch.tensor([0.1, 0.2, -0.1, 0.0], dtype=F64)
    lr.state["w"] = w.unsqueeze(0)
    lr.state["count"][0, 3] = 3
    A = torch.zeros(4, 6, 4, dtype=F64)
    for j, a in enumerate((4.0, 2.0, 3.0)):
        A[j, 0, 0] = a  # u[0] drives joint 0
        A[j, 1, 1] = 0.5  # u[1] drives joint 1
        A[j, 2, 0] = 1.0  # and u[0] joint 2 too, so that scaling (direction kept) differs from a clamp
    lr.state["A"][0, 3] = A
    lr.state["v"][0, 3, :3] = torch.tensor([[0.0, 0.2, 0.0, 0.0], [0.1, 0.0, 0.0, 0.0], [-0.1, 0.2, 0.0, 0.0]],
                                           dtype=F64)
    lr.state["theta"][0, 3, :3] = torch.tensor([[0.8, 0.0, 0.1, 0, 0, 0], [0.0, -0.5, 0, 0, 0, 0],
                                                [-0.2, 0.3, 0, 0, 0.4, 0]], dtype=F64)
    lr._cond = None
    return lr


U_HAND = torch.tensor([[[0.1, 0.2, 0.0, 0.0]]], dtype=F64)  # [1, 1, 4] = w_3
# offsets A^j (u - v^j) (anchor): slot 0: joints 0, 2 +0.4, +0.1 -> 1.2 (outside), 0.2; slot 1: joint 1 +0.1
# -> -0.4; slot 2: joints 0, 2 +0.6, +0.2 -> 0.4, 0.2


def test_candidates_anchor_coarse_output():
    for anchor in (True, False):
        lr = _hand_sc(anchor=anchor, min_moves=0, limit_aware=False)
        c, mu = lr.candidates(U_HAND)
        assert mu.tolist() == [[3]]
        th, A, v, w = lr.state["theta"][0, 3], lr.state["A"][0, 3], lr.state["v"][0, 3], lr.state["w"][0, 3]
        anchor_pt = v if anchor else w.expand(4, 4)  # Eq. (23) around v^j, or around w_mu (§4.2)
        expect = th + (A @ (U_HAND[0, 0] - anchor_pt).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(c.theta0[0, 0], expect, rtol=0, atol=1e-12)
        assert c.mask[0, 0].tolist() == [True, True, True, False]
    c, _ = _hand_sc(anchor=True, min_moves=0, limit_aware=False).candidates(U_HAND)
    torch.testing.assert_close(c.theta0[0, 0, :3, :3], torch.tensor([[1.2, 0.0, 0.2], [0.0, -0.4, 0.0],
                                                                     [0.4, 0.3, 0.2]], dtype=F64), rtol=0, atol=1e-12)


@pytest.mark.parametrize("moves,expect", [
    ([60, 10, 70], [True, False, True, False]),  # only the trained compete
    ([50, 49, 10], [True, False, False, False]),  # >= min_moves
    ([10, 10, 49], [True, True, True, False]),  # none trained: all live compete (fallback)
])
def test_candidates_min_moves(moves, expect):
    lr = _hand_sc(min_moves=50, limit_aware=False)
    lr.state["pairs"][0, 3, :3] = torch.tensor(moves, dtype=F64)
    lr.state["pairs"][0, 3, 3] = 1000.0  # a dead slot never becomes live
    c, _ = lr.candidates(U_HAND)
    assert c.mask[0, 0].tolist() == expect


def test_candidates_limit_aware_masks_and_scales():
    lr = _hand_sc(min_moves=0, limit_aware=True)
    c, _ = lr.candidates(U_HAND)
    assert c.mask[0, 0].tolist() == [False, True, True, False]  # slot 0's 1.2 leaves; 1 and 2 inside
    th0 = c.theta0[0, 0]
    # inside candidates are untouched; slot 0 is scaled along its offset to the limit: alpha = 0.2 / 0.4
    torch.testing.assert_close(th0[1, :2], torch.tensor([0.0, -0.4], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(th0[2, :2], torch.tensor([0.4, 0.3], dtype=F64), rtol=0, atol=1e-12)
    torch.testing.assert_close(th0[0], torch.tensor([1.0, 0.0, 0.15, 0, 0, 0], dtype=F64), rtol=0, atol=1e-12)
    # lazy arm from slot 0's centre: slot 0 would be the nearest, but it is masked -> slot 1 (0.95 vs 1.12)
    tc = lr.state["theta"][0, 3, 0].view(1, 1, 6)
    theta0 = lr.query(U_HAND, "la", tc)[0]
    torch.testing.assert_close(theta0[0, 0], th0[1], rtol=0, atol=0)
    # with the limit check off, the same hand bank yields slot 0 unmasked and outside
    c_off, _ = _hand_sc(min_moves=0, limit_aware=False).candidates(U_HAND)
    assert c_off.mask[0, 0].tolist() == [True, True, True, False] and float(c_off.theta0.abs().max()) > 1.1
    theta0_off = _hand_sc(min_moves=0, limit_aware=False).query(U_HAND, "la", tc)[0]
    assert float(theta0_off[0, 0, 0]) == pytest.approx(1.2, abs=1e-12)


def test_candidates_limit_aware_all_outside_are_scaled():
    lr = _hand_sc(min_moves=0, limit_aware=True)
    lr.state["A"][0, 3, 0, 0, 0] = 8.0  # slot 0: joint 0 0.8 + 0.8 = 1.6
    lr.state["A"][0, 3, 1, 1, 1] = -4.0  # slot 1: joint 1 -0.5 - 0.8 = -1.3
    lr.state["A"][0, 3, 2, 0, 0] = 7.5  # slot 2: joint 0 -0.2 + 1.5 = 1.3
    c, _ = lr.candidates(U_HAND)
    assert c.mask[0, 0].tolist() == [True, True, True, False]  # none inside: all live compete
    th, A, v = lr.state["theta"][0, 3, :3], lr.state["A"][0, 3, :3], lr.state["v"][0, 3, :3]
    offset = (A @ (U_HAND[0, 0] - v).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close((th + offset)[:, :2], torch.tensor([[1.6, 0.0], [0.0, -1.3], [1.3, 0.3]],
                                                                  dtype=F64), rtol=0, atol=1e-12)
    th0 = c.theta0[0, 0, :3]
    assert float(th0.abs().max()) <= 1 + 1e-12
    # theta^j + alpha_j offset_j, alpha by hand: 0.2 / 0.8, -0.5 / -0.8, 1.2 / 1.5 (the binding joint)
    alpha = torch.tensor([0.25, 0.625, 0.8], dtype=F64)
    torch.testing.assert_close(th0, th + alpha.unsqueeze(-1) * offset, rtol=0, atol=1e-12)
    torch.testing.assert_close(th0[:, :3], torch.tensor([[1.0, 0.0, 0.125], [0.0, -1.0, 0.0], [1.0, 0.3, 0.16]],
                                                        dtype=F64), rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------ 7. reach
@pytest.fixture(scope="module")
def trained(plant):
    """A 3x3x3 sc network after 300 steps, and 200 test targets (unit)."""
    lr = _train(plant, _sc_cfg(min_moves=10), [0], _unit_data(plant, [0], 300))
    g = torch.Generator().manual_seed(77)
    _, x, _ = plant.sample_workspace(200, generator=g, chunk=4096)
    u = plant.normaliser.u_to_unit(plant.project(x)).unsqueeze(0)  # [1, 200, 4]
    return lr, u


def _image_err(res, u):
    return (res.v - u).norm(dim=-1)  # [k+1, S, T]


def test_compact_drops_empty_slots_and_answers_the_same(plant, trained):
    """compact(): capacity -> the largest sub-cluster count; every reach (all criteria, fine
    steps, probes) is bit-identical to the padded banks'."""
    lr, u = trained
    up = UnitPlant(plant, limiter=True)
    padded = lr.with_options()
    padded.grow(lr.capacity + 20)
    small = padded.with_options()
    small.compact()
    most = int(lr.state["count"].max())
    assert small.capacity == most < padded.capacity and small.state["theta"].shape[2] == most
    lazy = torch.zeros(1, 200, 6, dtype=u.dtype)  # the arm's current configuration (LA)
    for crit in ("la", "ma", "mc"):
        a, b = padded.reach(u, up, crit, lazy, 3), small.reach(u, up, crit, lazy, 3)
        assert torch.equal(a.theta, b.theta) and torch.equal(a.v, b.v)


def test_queries_in_target_blocks_are_the_whole_batch(trained):
    """Eager queries run in blocks of QUERY_BLOCK targets (memory); 200 targets in blocks of 32
    (the last short) give the one-block answers bit for bit: ranked (3 deep, every criterion's
    theta0, A, valid) and query_local (theta0, A and the model Jacobian at a point)."""
    lr, u = trained
    whole = lr.with_options()
    whole.QUERY_BLOCK = u.shape[1]
    assert u.shape[1] % lr.QUERY_BLOCK != 0
    theta_c = torch.zeros(*u.shape[:2], 6, dtype=u.dtype)
    for crit in ("la", "ma", "mc"):
        for a, b in zip(lr.ranked(u, crit, theta_c, 3), whole.ranked(u, crit, theta_c, 3)):
            assert torch.equal(a, b), crit
    (ta, Aa, ja), (tb, Ab, jb) = lr.query_local(u, "la", theta_c), whole.query_local(u, "la", theta_c)
    assert torch.equal(ta, tb) and torch.equal(Aa, Ab) and torch.equal(ja(u * 0.9), jb(u * 0.9))
    c, mu = lr.candidates(u)
    assert not torch.equal(c.theta0, c.theta_centre)  # the offsets were applied
    assert torch.equal(c.A, lr.state["A"][lr.seeds.view(-1, 1), mu])  # gather_neuron: the advanced index


def test_shared_query_computes_candidates_once_per_block_and_answers_the_same(plant, trained, monkeypatch):
    """Inside shared_query(u, theta_current) the reaches to those targets with each criterion
    compute the candidates once per block (200 targets in blocks of 32: 7 calls for the three
    criteria, not 21) and give the unshared reaches bit for bit; other targets reached inside it
    get their own candidates, not the shared ones."""
    lr, u = trained
    up = UnitPlant(plant, limiter=True)
    lazy = torch.zeros(1, 200, 6, dtype=u.dtype)
    alone = {crit: lr.reach(u, up, crit, lazy, 3) for crit in ("la", "ma", "mc")}
    other = u.flip(1) * 0.95  # different targets, the same shape
    other_alone = lr.reach(other, up, "la", lazy, 3)
    calls = []
    candidates = type(lr).candidates
    monkeypatch.setattr(type(lr), "candidates", lambda self, *a, **k: calls.append(1) or candidates(self, *a, **k))
    with lr.shared_query(u, lazy):
        shared = {crit: lr.reach(u, up, crit, lazy, 3) for crit in ("la", "ma", "mc")}
        assert len(calls) == -(-200 // lr.QUERY_BLOCK) == 7
        other_shared = lr.reach(other, up, "la", lazy, 3)
    for crit in alone:
        assert torch.equal(alone[crit].theta, shared[crit].theta) and torch.equal(alone[crit].v, shared[crit].v), crit
    assert not torch.equal(alone["la"].theta[0], alone["mc"].theta[0])  # the criteria chose differently
    assert torch.equal(other_alone.theta, other_shared.theta) and not torch.equal(other_alone.theta, alone["la"].theta)
    calls.clear()
    lr.reach(u, up, "la", lazy, 3)  # outside it: computed again
    assert len(calls) == 7


def test_isolated_evaluation_with_sensor_noise_reaches_criterion_by_criterion(plant, trained):
    """A plant that draws noise is reached criterion by criterion (each reach sees the noise it
    always saw): la's errors with [la, mc] are those of la alone, over 4 chunks; chunk by chunk
    (the noise-free order) mc's first chunk would take the noise of la's second."""
    import copy

    from vmc_torch import pipeline
    from vmc_torch.plant import SensorNoise

    noisy = copy.copy(plant)
    noisy.noise = SensorNoise(0.3)
    lr = trained[0]
    run = lambda crit: pipeline.evaluate_isolated(lr, noisy, 64, crit, 2, chunk=16, noise_seed=5)  # noqa: E731
    both, alone = run(["la", "mc"]), run(["la"])
    assert all(torch.equal(both["la"][k], alone["la"][k]) for k in alone["la"])
    quiet = pipeline.evaluate_isolated(lr, plant, 64, ["la", "mc"], 2, chunk=16, noise_seed=5)
    assert not torch.equal(quiet["la"]["pixel"], both["la"]["pixel"])  # the noise was drawn


def test_isolated_evaluation_sharded_over_processes_is_identical(plant, trained):
    """pipeline.evaluate_isolated(workers=2) (two forked processes, a shard of the seeds each)
    gives every error tensor of the one-process run, bit for bit, seeds in order."""
    from vmc_torch import pipeline

    lr = trained[0].replicate(2)
    lr.state["theta"][1] = lr.state["theta"][1] + 0.01  # the second network differs from the first
    one = pipeline.evaluate_isolated(lr, plant, 64, ["la", "mc"], 2, workers=1)
    two = pipeline.evaluate_isolated(lr, plant, 64, ["la", "mc"], 2, workers=2)
    assert one.keys() == two.keys() and all(torch.equal(one[c][k], two[c][k]) for c in one for k in one[c])
    assert not torch.equal(one["la"]["cartesian_mm"][:, 0], one["la"]["cartesian_mm"][:, 1])


def test_reach_limit_aware_stays_inside(plant, trained):
    lr, u = trained
    up = UnitPlant(plant, limiter=True)
    lr.limit_aware, lr.backtracks = True, 0
    res = lr.reach(u, up, "ma", None, fine_steps=3)
    assert not bool(res.outside.any())
    assert float(res.theta.abs().max()) <= 1.0
    assert torch.equal(res.robot_moves, torch.full_like(res.robot_moves, 4.0))  # no backtracking: 1 + fine_steps
    # the same network without the limit check asks for more than the limits somewhere
    lr.limit_aware = False
    try:
        off = lr.reach(u, up, "ma", None, fine_steps=3)
    finally:
        lr.limit_aware = True
    assert int(off.outside.any(0).sum()) > 0
    # without the hard limiter either, a limit-aware network still never leaves
    res_free = lr.reach(u, UnitPlant(plant, limiter=False), "ma", None, fine_steps=3)
    assert float(res_free.theta.abs().max()) <= 1.0 and not bool(res_free.outside.any())


def _backtrack_reference(lr, up, u, res, bt):
    """Eq. (28) with limit-aware scaling and backtracking, one target and one fine step at a time,
    from the reach's own theta_{k-1}, v_{k-1}: -> (theta [k, T, 6], v [k, T, 4], moves [T], halvings [k, T],
    frozen [T]).  frozen: some scaled step was < 1e-9 (a joint on its limit, pushed outward: alpha ~ 0);
    there "worse" compares two equal errors up to rounding, so the halving count is a coin toss."""
    A = lr.query(u, "ma", None)[1]
    K, T = res.theta.shape[0] - 1, u.shape[1]
    theta = torch.empty(K, T, 6, dtype=F64)
    v = torch.empty(K, T, 4, dtype=F64)
    halvings = torch.zeros(K, T, dtype=torch.long)
    frozen = torch.zeros(T, dtype=torch.bool)
    for k in range(1, K + 1):
        for i in range(T):
            th_prev, v_prev, target = res.theta[k - 1, 0, i], res.v[k - 1, 0, i], u[0, i]
            step = A[0, i] @ (target - v_prev)
            step = free_step(th_prev, step)
            step = step * step_into_limits(th_prev, step)
            frozen[i] |= float(step.norm()) < 1e-9
            e_prev = float((target - v_prev).norm())
            cand = th_prev + step
            seen = up.observe(cand)[0]
            for b in range(bt + 1 if bt else 0):  # backtracks=0: no check at all
                if float((target - seen).norm()) <= e_prev:
                    break
                halvings[k - 1, i] += 1
                if b == bt:  # still worse after the last halving: undone, the arm goes back
                    cand, seen = th_prev, v_prev
                    break
                step = step / 2
                cand = th_prev + step
                seen = up.observe(cand)[0]
            theta[k - 1, i], v[k - 1, i] = cand, seen
    moves = 1 + (1 + halvings).sum(0).to(F64)
    return theta, v, moves, halvings, frozen


def test_reach_backtracking(plant, trained):
    lr, u = trained
    up = UnitPlant(plant, limiter=True)
    fine = 3
    frac, final, n_frozen = {}, {}, {}
    for bt in (0, 3):
        lr.limit_aware, lr.backtracks = True, bt
        lr.fine_point = "anchor"  # the reference steps with the query's A (the landing Jacobian: below)
        res = lr.reach(u, up, "ma", None, fine_steps=fine)
        assert not bool(res.outside.any()) and float(res.theta.abs().max()) <= 1.0
        theta, v, moves, halvings, frozen = _backtrack_reference(lr, up, u, res, bt)
        torch.testing.assert_close(res.theta[1:, 0], theta, rtol=0, atol=1e-12)
        torch.testing.assert_close(res.v[1:, 0], v, rtol=0, atol=1e-12)
        n_frozen[bt] = int(frozen.sum())
        assert torch.equal(res.robot_moves[0, ~frozen], moves[~frozen])  # coarse + fine + one per halving
        most = 1 + fine * (2 + bt) if bt else 1 + fine  # halvings, plus the move back of an undone step
        assert bool((res.robot_moves >= 1 + fine).all()) and bool((res.robot_moves <= most).all())
        err = _image_err(res, u)[:, 0]  # [k+1, T]
        grew = err[1:] > err[:-1]
        if bt:  # a step still worse after every halving is undone: the error never grows
            assert not bool(grew.any())
        frac[bt] = float((~grew).all(0).to(F64).mean())
        final[bt] = float(err[-1].mean())
        if bt:
            assert int(halvings.sum()) > 50  # backtracking acted
    lr.backtracks, lr.fine_point = 3, "landing"
    print(f"\nfraction of targets whose image error never grows over {fine} fine steps: "
          f"backtracks=0 {frac[0]:.3f}, backtracks=3 {frac[3]:.3f}; final mean error (unit) {final}; "
          f"targets with a frozen step (a joint on its limit) {n_frozen}")
    assert frac[3] > frac[0] + 0.03, frac
    assert final[3] < 0.9 * final[0], final


# ------------------------------------------------------------------------------------ 8. flags
def test_flags_change_the_jacobians(plant):
    data = _unit_data(plant, [0], 30)
    base = _train(plant, _sc_cfg(), [0], data)
    eq26 = _train(plant, _sc_cfg(jacobian="eq26", quadratic=False), [0], data)
    no_anchor = _train(plant, _sc_cfg(anchor=False, quadratic=False), [0], data)
    for other in (eq26, no_anchor):
        assert torch.equal(other.state["count"], base.state["count"])
        assert float((other.state["A"] - base.state["A"]).abs().max()) > 1e-3
    # moves per step: rls with anchors learns from 2 pairs a step, eq26 and rls without anchors from 1
    assert float(base.state["pairs"].sum()) == 2 * float(eq26.state["pairs"].sum())
    assert float(no_anchor.state["pairs"].sum()) == float(eq26.state["pairs"].sum())
    # eq26 keeps R, Q at their creation values (ridge I, A R) only through new_subclusters
    live = torch.arange(eq26.capacity) < eq26.state["count"].unsqueeze(-1)
    assert torch.equal(eq26.state["R"][live], eq26.ridge * torch.eye(4, dtype=F64).expand(int(live.sum()), 4, 4))


@pytest.mark.parametrize("option,value", [("jacobian", "x"), ("forget", 0.0), ("forget", 1.5), ("ridge", 0.0),
                                          ("ridge", -1e-4), ("explore", -1.0)])
def test_bad_values_raise_config_error(option, value):
    with pytest.raises(ConfigError, match=option):
        build_learner("sc", 1, 10, 6, "cpu", F64, **_sc_cfg(**{option: value}))
    with pytest.raises(ConfigError, match=f"model.{option}"):
        RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, dtype=F64, **{option: value})


# ------------------------------------------------------------------------------------ 9. test-time refinements
def test_broyden_update_is_the_secant_rank_one_step():
    g = torch.Generator().manual_seed(3)
    A = torch.randn(6, 4, generator=g, dtype=F64)
    dtheta = torch.randn(6, generator=g, dtype=F64)
    dv = torch.randn(4, generator=g, dtype=F64)
    A1 = broyden_update(A, dtheta, dv)
    torch.testing.assert_close(A1 @ dv, dtheta, rtol=0, atol=1e-12)  # the secant condition
    w = torch.randn(4, generator=g, dtype=F64)
    w = w - (w @ dv) / (dv @ dv) * dv  # a direction orthogonal to dv is left alone
    torch.testing.assert_close(A1 @ w, A @ w, rtol=0, atol=1e-12)
    assert torch.equal(broyden_update(A, dtheta, torch.zeros(4, dtype=F64)), A)  # no move: no change


def test_broyden_and_cond_filter_in_reach(plant, trained):
    lr, u = trained
    up = UnitPlant(plant, limiter=True)
    lr.limit_aware, lr.backtracks = True, 3
    err = {}
    for flag in (False, True):
        lr.broyden = flag
        res = lr.reach(u, up, "ma", None, fine_steps=4)
        err[flag] = _image_err(res, u)[:, 0]
        assert not bool(res.outside.any())
    lr.broyden = False
    torch.testing.assert_close(err[True][0], err[False][0], rtol=0, atol=1e-12)  # the coarse move is the same
    assert float(err[True][-1].mean()) < float(err[False][-1].mean())  # later steps learn from the earlier ones
    # max_cond_ratio: the chosen sub-cluster's cond is within the ratio of the neuron's best
    lr.max_cond_ratio = 2.0
    c, _ = lr.candidates(u, None)
    best = torch.where(c.mask, c.cond, torch.full_like(c.cond, float("inf"))).amin(-1)
    chosen = torch.gather(c.cond, 2, choose(c, "ma").unsqueeze(-1)).squeeze(-1)
    assert bool((chosen <= 2.0 * best + 1e-9).all())
    lr.max_cond_ratio = 0.0


def test_anchor_radius_keeps_only_nearby_anchors(plant, trained):
    lr, u = trained
    lr.anchor_radius, min_moves = 0.05, lr.min_moves
    lr.min_moves = 0  # so the live slots are the ones the radius filters
    c, mu = lr.candidates(u, None)
    d = (u.unsqueeze(-2) - lr.state["v"][lr.seeds.view(-1, 1), mu]).norm(dim=-1)
    live = torch.arange(lr.capacity) < lr.state["count"][lr.seeds.view(-1, 1), mu].unsqueeze(-1)
    nearest = torch.where(live, d, torch.full_like(d, float("inf"))).amin(-1, keepdim=True)
    assert bool((d[c.mask] <= (nearest.expand_as(d))[c.mask] + 0.05 + 1e-12).all())
    assert bool(c.mask.any(-1).all())  # every target keeps at least its nearest-anchor candidate
    lr.anchor_radius = 0.0
    c_all, _ = lr.candidates(u, None)
    assert int(c_all.mask.sum()) > int(c.mask.sum())
    lr.min_moves = min_moves


def test_online_anchor_rule_moves_similar_anchors_by_the_coarse_error(plant, trained):
    lr, u = trained
    up = UnitPlant(plant, limiter=True)
    u1 = u[:, :1]
    res = lr.reach(u1, up, "ma", None, fine_steps=1)
    before = lr.state["v"].clone()
    c, mu = lr.candidates(u1, None)
    beta = choose(c, "ma")  # the choice the reach made (before the anchors move)
    lr.online_anchor_eta, lr.online_anchor_sigma = 0.5, 1.5
    lr.adapt(u1, res, up, "ma", None)
    lr.online_anchor_eta = 0.0
    moved = (lr.state["v"] - before).norm(dim=-1) > 0  # [S, L, C]
    e = res.v[0] - u1  # the coarse error, [S, 1, 4]
    s = 0
    # the chosen sub-cluster itself moved by eta * h(0) * e = 0.5 e
    delta = lr.state["v"][s, mu[s, 0], beta[s, 0]] - before[s, mu[s, 0], beta[s, 0]]
    if float(e[s, 0].norm()) <= 0.2:
        torch.testing.assert_close(delta, 0.5 * e[s, 0], rtol=0, atol=1e-9)
    assert bool(moved.any())
    lr.state["v"] = before


def test_quadratic_adapt_is_the_secant_step_in_the_features(plant, trained):
    """Eq. (26) online with the quadratic model: the chosen sub-cluster's M takes the secant step
    over the move's feature change df = f(v1 - v^j) - f(v0 - v^j), so its residual on the move
    shrinks by (1 - rate): dtheta - M' df = (1 - rate) (dtheta - M df); A = M'[..., :4]; no other
    sub-cluster changes."""
    lr, u = trained
    assert lr.quadratic
    up = UnitPlant(plant, limiter=True)
    u1 = u[:, 3:4]
    res = lr.reach(u1, up, "mc", None, fine_steps=1)
    c, mu = lr.candidates(u1, None)
    m, b = int(mu[0, 0]), int(choose(c, "mc")[0, 0])
    before = {k: lr.state[k].clone() for k in ("M", "A", "v")}
    eta, lr.online_anchor_eta = lr.online_anchor_eta, 0.0  # the anchors' own rule is tested above
    lr.adapt(u1, res, up, "mc", None)
    lr.online_anchor_eta = eta
    rate = lr.schedules.pairs["eta_a"][1]
    anchor = before["v"][0, m, b]
    df = quad_features(lr.E, res.v[1, 0, 0] - anchor) - quad_features(lr.E, res.v[0, 0, 0] - anchor)
    dtheta = res.theta[1, 0, 0] - res.theta[0, 0, 0]
    old = dtheta - before["M"][0, m, b] @ df
    new = dtheta - lr.state["M"][0, m, b] @ df
    assert float(old.norm()) > 1e-4, "the move was already predicted: nothing to check"
    torch.testing.assert_close(new, (1 - rate) * old, rtol=0, atol=1e-10)
    torch.testing.assert_close(lr.state["A"][0, m, b], lr.state["M"][0, m, b, :, :4], rtol=0, atol=0)
    changed = (lr.state["M"] != before["M"]).flatten(3).any(-1)  # [S, L, C]
    assert changed.sum() == 1 and bool(changed[0, m, b])
    for k, v in before.items():
        lr.state[k] = v


# ------------------------------------------------------------------------------------ 10. stalled reaches
def test_ranked_orders_candidates_by_the_criterion():
    lr = _hand_sc(min_moves=0, limit_aware=False)
    tc = torch.tensor([[[0.0, -0.5, 0, 0, 0, 0]]], dtype=F64)  # on slot 1's centre
    theta0, A, valid = lr.ranked(U_HAND, "la", tc, 4)
    c, _ = lr.candidates(U_HAND, tc)
    # lazy arm distances from tc: slot 1 = 0, slot 2 = ||(-0.2, 0.8, 0, 0, 0.4)|| = 0.92, slot 0 = 0.96
    for rank, slot in enumerate((1, 2, 0)):
        torch.testing.assert_close(theta0[rank, 0, 0], c.theta0[0, 0, slot], rtol=0, atol=0)
        torch.testing.assert_close(A[rank, 0, 0], c.A[0, 0, slot], rtol=0, atol=0)
    assert valid[:, 0, 0].tolist() == [True, True, True, False]  # 3 live candidates, the 4th rank is padding
    torch.testing.assert_close(lr.query(U_HAND, "la", tc)[0], theta0[0])


def test_probe_jacobian_matches_autograd(plant):
    from vmc_torch.learners.reach import probe_jacobian
    up = UnitPlant(plant, limiter=False)
    g = torch.Generator().manual_seed(5)
    theta = (torch.rand(7, 6, generator=g, dtype=F64) * 2 - 1) * 0.9
    theta[0, 2] = 0.999995  # next to a limit: that joint is probed inwards
    v, _ = up.observe(theta)
    J = probe_jacobian(up, theta, v, 1e-6)  # [7, 4, 6]
    J_true = torch.stack([torch.func.jacrev(lambda t: up.observe(t)[0])(t) for t in theta])
    torch.testing.assert_close(J, J_true, rtol=0, atol=1e-4 * float(J_true.abs().max()))


def test_probe_rescues_stalled_reaches(plant):
    """The hand-made neuron with useless Jacobians (A = 0: every fine step stands still) and anchors
    where its centres are seen; targets just off the chosen centre (MA: slot 1). Every reach stalls
    after its first fine step: with probe=1 the second fine step is the Newton step of the measured
    J (6 extra moves)."""
    up = UnitPlant(plant, limiter=True)
    g = torch.Generator().manual_seed(11)

    def hand(**kw):
        lr = _hand_sc(min_moves=0, limit_aware=True, backtracks=0, broyden=False, stall_px=0.0, **kw)
        lr.state["A"].zero_()
        lr.state["v"][0, 3, :3] = up.observe(lr.state["theta"][0, 3, :3])[0]
        lr._cond = None
        return lr

    lr = hand()
    centre = lr.state["theta"][0, 3, 1]
    u = up.observe(centre + 0.005 * torch.randn(1, 20, 6, generator=g, dtype=F64))[0]  # [1, 20, 4]
    still = lr.reach(u, up, "ma", None, fine_steps=3)
    err0 = _image_err(still, u)[:, 0]
    torch.testing.assert_close(still.theta[:, 0], centre.expand(4, 20, 6), rtol=0, atol=0)  # never moves
    res = hand(probe=1, probe_step=1e-5).reach(u, up, "ma", None, fine_steps=3)
    err = _image_err(res, u)[:, 0]
    torch.testing.assert_close(err[:2], err0[:2])  # coarse and first fine step: the network's own
    assert float((err[2] / err[1]).max()) < 0.05  # a Newton step on the measured J
    assert torch.equal(res.robot_moves[0], torch.full((20,), 4.0 + 6, dtype=F64))  # 6 probes each, once
    assert float(res.theta.abs().max()) <= 1.0 and not bool(res.outside.any())


def test_probe_budget_probes_the_first_stalled_reaches_only(plant, monkeypatch):
    """Fixed shapes: one fine step probes at most max(PROBE_MIN, budget x batch) reaches, the
    stalled ones in batch order; the others take their (useless, A = 0) fine step unprobed."""
    import vmc_torch.learners.reach as reach_mod

    monkeypatch.setattr(reach_mod, "PROBE_MIN", 8)
    up = UnitPlant(plant, limiter=True)
    g = torch.Generator().manual_seed(11)
    lr = _hand_sc(min_moves=0, limit_aware=True, backtracks=0, broyden=False, stall_px=0.0, probe=1, probe_step=1e-5)
    lr.state["A"].zero_()
    lr.state["v"][0, 3, :3] = up.observe(lr.state["theta"][0, 3, :3])[0]
    lr._cond = None
    centre = lr.state["theta"][0, 3, 1]
    u = up.observe(centre + 0.005 * torch.randn(1, 20, 6, generator=g, dtype=F64))[0]  # every reach stalls
    res = lr.reach(u, up, "ma", None, fine_steps=2)  # 20 targets: K = max(8, ceil(0.125 x 20)) = 8
    probed = res.robot_moves[0] == 3.0 + 6
    assert torch.equal(probed, torch.arange(20) < 8)
    err = _image_err(res, u)[:, 0]
    assert float((err[2, :8] / err[1, :8]).max()) < 0.05 and torch.equal(err[2, 8:], err[1, 8:])


@pytest.mark.parametrize("option,value", [("stall_ratio", 0.0), ("stall_ratio", 1.5),
                                          ("stall_px", -1.0), ("probe", -1), ("probe_step", 0.0)])
def test_bad_stall_options_raise_config_error(option, value):
    with pytest.raises(ConfigError, match=f"model.{option}"):
        RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, dtype=F64, **{option: value})


# ------------------------------------------------------------------------------------ issue 13 options
def test_track_error_running_mean_and_max_error_ratio_mask():
    """track_error r: err = ||v0 - u_t|| at a sub-cluster's first learning step, then
    err <- err + r (||v0 - u_t|| - err); max_error_ratio keeps err <= ratio x the best."""
    lr = RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, capacity=2, dtype=F64,
                      **{**BARE, "track_error": 0.25, "max_error_ratio": 2.0, "min_moves": 0})
    g = torch.Generator().manual_seed(5)
    bank = _hand_bank(lr, g)
    bank["err"] = torch.zeros(1, 2, dtype=F64)
    live = torch.tensor([[True, True]])
    lr0 = lr.schedules.values(torch.tensor(0.0, dtype=F64))
    u = torch.zeros(1, 4, dtype=F64)
    v0 = torch.tensor([[[0.3, 0.4, 0, 0], [0.0, 0.1, 0, 0]]], dtype=F64)  # errors 0.5, 0.1
    th0 = bank["theta"] + 0.01
    lr.learn_jacobians(bank, live, u, th0, v0, th0 + 0.01, v0 + 0.01, lr0)
    torch.testing.assert_close(bank["err"], torch.tensor([[0.5, 0.1]], dtype=F64))
    lr.learn_jacobians(bank, live, u, th0, torch.zeros_like(v0), th0 + 0.01, v0 + 0.01, lr0)  # errors 0, 0
    torch.testing.assert_close(bank["err"], torch.tensor([[0.375, 0.075]], dtype=F64))
    # the mask: neuron 0 with these two sub-clusters; 0.375 > 2 x 0.075, so only slot 1 competes
    lr.init_state([torch.Generator().manual_seed(0)])
    lr.state["w"][0] = 5.0
    lr.state["w"][0, 0] = 0.0
    lr.state["count"][0, 0] = 2
    lr.state["err"][0, 0] = bank["err"][0]
    c, _ = lr.candidates(torch.zeros(1, 1, 4, dtype=F64), None)
    assert c.mask[0, 0].tolist() == [False, True]
    c, _ = lr.with_options(max_error_ratio=6.0).candidates(torch.zeros(1, 1, 4, dtype=F64), None)
    assert c.mask[0, 0].tolist() == [True, True]


# ------------------------------------------------------------------------------------ quadratic
def _quad_learner(**over):
    return RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, capacity=2, dtype=F64,
                        **{**BARE, "forget": 1.0, "ridge": 1e-9, "ridge_quad": 1e-9, "quadratic": True, **over})


def _quad_bank(lr, g):
    """S = 1, C = 2 as _hand_bank, with the quadratic model at creation: M = [A, 0]."""
    A0 = 0.1 * torch.randn(1, 2, 6, 4, generator=g, dtype=F64)
    M0 = torch.cat([A0, torch.zeros(1, 2, 6, 10, dtype=F64)], -1)
    R = lr._ridge_eye(1, 2, n=14)
    return {"theta": 0.3 * torch.randn(1, 2, 6, generator=g, dtype=F64), "A": A0.clone(),
            "v": 0.05 * torch.randn(1, 2, 4, generator=g, dtype=F64), "M": M0, "R": R, "Q": M0 @ R,
            "pairs": torch.zeros(1, 2, dtype=F64)}


def _quad_map(g):
    """A hand-made curved inverse map g(d) = A d + 1/2 H[d, d] (H symmetric per joint): -> (g, A, H)."""
    A = torch.randn(6, 4, generator=g, dtype=F64)
    H = torch.randn(6, 4, 4, generator=g, dtype=F64)
    H = H + H.transpose(-1, -2)
    return (lambda d: (A @ d.unsqueeze(-1)).squeeze(-1) + 0.5 * torch.einsum("nkm,...k,...m->...n", H, d, d)), A, H


def _feed_quad(lr, bank, gmap, n, g, live):
    """n calls of learn_jacobians with exact pairs of theta(v) = theta^j + gmap(v - v^j) (slot 0 live)."""
    for _ in range(n):
        v0 = bank["v"] + 0.1 * torch.randn(1, 2, 4, generator=g, dtype=F64)
        v1 = v0 + 0.03 * torch.randn(1, 2, 4, generator=g, dtype=F64)
        theta = lambda v: bank["theta"] + gmap(v - bank["v"])
        lr.learn_jacobians(bank, live, None, theta(v0), v0, theta(v1), v1,
                           lr.schedules.values(torch.tensor(0.0, dtype=F64)))


def test_quadratic_rls_recovers_a_curved_map_and_its_jacobian():
    """Pairs from theta(v) = theta^j + g(v - v^j): the 14-feature RLS recovers A and H to 1e-4 (the
    linear RLS cannot: its A is off by ~H d), A = M[..., :4] is the Jacobian at the anchor, the
    coarse offset is the map itself and the landing Jacobian matches a finite difference."""
    g = torch.Generator().manual_seed(5)
    gmap, A_t, H_t = _quad_map(g)
    live = torch.tensor([[True, False]])
    lr, lin = _quad_learner(), _quad_learner(quadratic=False)
    b = _quad_bank(lr, g)
    b_lin = {k: v.clone() for k, v in b.items() if k in ("theta", "A", "v", "pairs")}
    R4 = lin.ridge * torch.eye(4, dtype=F64)
    b_lin.update(R=R4.expand(1, 2, 4, 4).clone(), Q=b_lin["A"] @ R4)
    dead = {k: v[:, 1].clone() for k, v in b.items()}
    g_lin = torch.Generator().manual_seed(7)
    _feed_quad(lr, b, gmap, 40, g, live)
    _feed_quad(lin, b_lin, gmap, 40, g_lin, live)
    i, j = torch.triu_indices(4, 4)
    H_coef = H_t[:, i, j] * QUAD_SCALE  # the coefficient of phi / QUAD_SCALE: H_ii (d_i^2 / 2), H_ij (d_i d_j)
    torch.testing.assert_close(b["M"][0, 0], torch.cat([A_t, H_coef], -1), rtol=0, atol=1e-4)
    assert torch.equal(b["A"][0, 0], b["M"][0, 0, :, :4])
    assert float(b["pairs"][0, 0]) == 80
    assert float((b_lin["A"][0, 0] - A_t).abs().max()) > 1e-2  # a constant A cannot fit it
    for k, v in dead.items():
        assert torch.equal(b[k][:, 1], v), k
    # the model: offset(u) = theta(u) - theta^j, and its Jacobian at a landing = finite difference
    u = b["v"] + 0.08 * torch.randn(1, 2, 4, generator=g, dtype=F64)
    offset = lambda uu: (b["M"] @ quad_features(lr.E, uu - b["v"]).unsqueeze(-1)).squeeze(-1)[0, 0]
    torch.testing.assert_close(offset(u), gmap(u - b["v"])[0, 0], rtol=0, atol=1e-4)
    J = quad_jacobian(lr.E, b["M"], u - b["v"])[0, 0]
    h = 1e-6
    fd = torch.stack([(offset(u + h * e) - offset(u - h * e)) / (2 * h) for e in torch.eye(4, dtype=F64)], -1)
    torch.testing.assert_close(J, fd, rtol=0, atol=1e-7)
    torch.testing.assert_close(J, A_t + torch.einsum("nkm,m->nk", H_t, (u - b["v"])[0, 0]), rtol=0, atol=1e-3)


def test_shift_quadratic_is_the_fit_around_the_moved_anchor():
    """Statistics of pairs around anchor v, shifted by delta, equal the statistics of the same pairs
    around v + delta (R, Q), and M T is the same model seen from the new anchor."""
    g = torch.Generator().manual_seed(8)
    E = quad_index(dtype=F64)
    v, delta = 0.1 * torch.randn(4, generator=g, dtype=F64), 0.05 * torch.randn(4, generator=g, dtype=F64)
    va, vb = 0.1 * torch.randn(20, 4, generator=g, dtype=F64), 0.1 * torch.randn(20, 4, generator=g, dtype=F64)
    dth = torch.randn(20, 6, generator=g, dtype=F64)
    stats = lambda c: ((f := quad_features(E, vb - c) - quad_features(E, va - c)).T @ f, dth.T @ f)
    R, Q = stats(v)
    M = torch.randn(6, 14, generator=g, dtype=F64)
    R1, Q1, M1 = shift_quadratic(E, R, Q, M, delta)
    R_ref, Q_ref = stats(v + delta)
    torch.testing.assert_close(R1, R_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(Q1, Q_ref, rtol=0, atol=1e-12)
    u = 0.1 * torch.randn(4, generator=g, dtype=F64)  # theta(u) - theta(v + delta), both ways
    old = M @ (quad_features(E, u - v) - quad_features(E, delta))
    torch.testing.assert_close(M1 @ quad_features(E, u - v - delta), old, rtol=0, atol=1e-12)


def test_quadratic_ridge_falls_back_to_linear_where_data_are_few():
    """A large ridge_quad keeps H near 0 on the same curved pairs."""
    g = torch.Generator().manual_seed(6)
    gmap, _, _ = _quad_map(g)
    lr = _quad_learner(ridge=1e-6, ridge_quad=1e3)
    b = _quad_bank(lr, g)
    _feed_quad(lr, b, gmap, 10, g, torch.tensor([[True, False]]))
    assert float(b["M"][0, 0, :, 4:].abs().max()) < 1e-3


def test_quadratic_training_and_landing_jacobian_in_the_reach(plant):
    """quadratic trains (R 14 x 14, re-centred as anchors move), survives bank growth, and its
    reach's first fine step uses the chosen model's Jacobian at the coarse landing."""
    data = _unit_data(plant, [0], 120)
    lr = _train(plant, _sc_cfg(quadratic=True, capacity=2, min_moves=0, limit_aware=False, backtracks=0), [0], data)
    assert lr.state["R"].shape[-2:] == (14, 14) and lr.state["M"].shape[-2:] == (6, 14)
    live = torch.arange(lr.capacity) < lr.state["count"].unsqueeze(-1)
    assert int(live.sum()) > 2 and lr.capacity > 2  # grown
    dead = ~live
    torch.testing.assert_close(lr.state["R"][dead], lr._ridge_eye(int(dead.sum()), n=14), rtol=0, atol=0)
    assert torch.equal(lr.state["A"][live], lr.state["M"][live][..., :4])
    assert float(lr.state["M"][live][..., 4:].abs().max()) > 1e-4  # it did learn curvature
    u = data[0][:, :7]
    uplant = UnitPlant(plant, limiter=True)
    tc = torch.zeros(1, 7, 6, dtype=F64)
    res = lr.reach(u, uplant, "la", tc, fine_steps=1)
    theta0, A, jac = lr.query_local(u, "la", tc)
    torch.testing.assert_close(res.theta[0], theta0.clamp(-1, 1), rtol=0, atol=0)
    step = (jac(res.v[0]) @ (u - res.v[0]).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(res.theta[1], (res.theta[0] + step).clamp(-1, 1), rtol=0, atol=1e-12)
    mid = lr.with_options(fine_point="midpoint").reach(u, uplant, "la", tc, fine_steps=1)
    step = (jac((res.v[0] + u) / 2) @ (u - res.v[0]).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(mid.theta[1], (res.theta[0] + step).clamp(-1, 1), rtol=0, atol=1e-12)
    plain = lr.with_options(fine_point="anchor").reach(u, uplant, "la", tc, fine_steps=1)
    torch.testing.assert_close(plain.theta[0], res.theta[0], rtol=0, atol=0)  # the same coarse move
    assert float((plain.theta[1] - res.theta[1]).abs().max()) > 1e-6


@pytest.mark.parametrize("over", [dict(ridge_quad=0.0), dict(quadratic=True, jacobian="eq26"),
                                  dict(quadratic=True, anchor=False),
                                  dict(fine_point="x")])
def test_quadratic_bad_combinations_raise_config_error(over):
    with pytest.raises(ConfigError, match="model.(ridge_quad|quadratic|fine_point)"):
        RedundantSOM(1, 10, lattice=[2, 2, 2], **SCHED, dtype=F64, **over)


def test_quadratic_training_fine_step_and_recentring_fast_path():
    """The training fine move is J(landing) (u - v0) (midpoint: J((v0 + u) / 2)), and the one-slot
    re-centring (sigma_sub <= ONE_MOVED_SIGMA) equals shift_quadratic over every slot."""
    g = torch.Generator().manual_seed(9)
    lr = _quad_learner()
    b = _quad_bank(lr, g)
    b["M"] = torch.randn(1, 2, 6, 14, generator=g, dtype=F64)
    v0 = b["v"] + 0.05 * torch.randn(1, 2, 4, generator=g, dtype=F64)
    u = 0.1 * torch.randn(1, 1, 4, generator=g, dtype=F64)
    for point, at in (("landing", v0), ("midpoint", (v0 + u) / 2)):
        step = _quad_learner(fine_point=point).fine_step(b, v0, u)
        ref = (quad_jacobian(lr.E, b["M"], at - b["v"]) @ (u - v0).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(step, ref, rtol=0, atol=1e-12)
    R = torch.randn(1, 2, 14, 14, generator=g, dtype=F64)
    b.update(R=R @ R.transpose(-1, -2), Q=torch.randn(1, 2, 6, 14, generator=g, dtype=F64))
    delta = torch.zeros(1, 2, 4, dtype=F64)
    delta[0, 1] = 0.03 * torch.randn(4, generator=g, dtype=F64)
    ref = shift_quadratic(lr.E, b["R"], b["Q"], b["M"], delta)
    fast = {k: x[0] for k, x in b.items()}  # a step's rows: [P, ...], here the neuron's 2 slots
    lr._recentre(fast, delta[0], torch.tensor([1]))  # Eq. (22) moved slot 1 only
    for k, r in zip(("R", "Q", "M"), ref):
        torch.testing.assert_close(fast[k], r[0], rtol=0, atol=1e-12)
    assert torch.equal(fast["A"], fast["M"][..., :4]) and torch.equal(fast["R"][0], b["R"][0, 0])
