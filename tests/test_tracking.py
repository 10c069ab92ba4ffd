"""Trajectory tracking (vmc_torch.tracking): the metrics, paths nobody tuned on (other planes and
heights, sharp corners, the workspace edge, a revisited point, several laps), continuity and
accuracy with a small network trained here, and bad paths refused with one line."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from vmc_torch import pipeline
from vmc_torch.learners import UnitPlant
from vmc_torch.tracking import TrackOptions, is_closed, joint_steps, revisits, track_path, trajectory_report

SMALL = ["data.n_train=3000", "eval.n_test=200", "eval.chunk=256", "eval.fine_steps=1", "model.lattice=[4,4,4]",
         "log.every=500", "log.figures=false", "log.progress=false", "log.tensorboard=false", "n_seeds=2", "workers=1"]
SEVEN_DEG = math.radians(7)


ROOT = Path(__file__).resolve().parents[1]


def run(module: str, args, cwd: Path):
    """The entry point of this checkout (not whichever vmc_torch is installed), run in cwd."""
    import os

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env=env)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 2-seed sc checkpoint on a 4x4x4 lattice, 3000 samples (about 10 s)."""
    out = tmp_path_factory.mktemp("small")
    proc = run("vmc_torch.train", SMALL + [f"hydra.run.dir={out}"], out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    loaded = pipeline.load(out / "checkpoint.safetensors", "cpu", torch.float32)
    return out / "checkpoint.safetensors", loaded.learner, loaded.plant


# ---------------------------------------------------------------- paths of our own
def polyline(corners, per_segment):
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64)
        t = torch.linspace(0, 1, per_segment + 1, dtype=torch.float64)[:-1, None]
        pts.append(a + t * (b - a))
    return torch.cat(pts)


def closed_again(p):
    """The path and its first point again: the closing gap then compares the same target."""
    return torch.cat([p, p[:1]])


def circle(c, r, n, plane="xy"):
    t = torch.arange(n, dtype=torch.float64) * 2 * math.pi / n
    p = torch.tensor(c, dtype=torch.float64).repeat(n, 1)
    i, j = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}[plane]
    p[:, i] += r * torch.cos(t)
    p[:, j] += r * torch.sin(t)
    return p


PATHS = {  # name: (points [P, 3] m, closed)
    "low_diagonal": (torch.stack([torch.linspace(-0.2, 0.2, 200, dtype=torch.float64),
                                  torch.linspace(0.4, 0.7, 200, dtype=torch.float64),
                                  torch.full((200,), 0.1, dtype=torch.float64)], -1), False),
    "square_corners_high": (closed_again(polyline([(-0.1, 0.45, 0.35), (0.1, 0.45, 0.35), (0.1, 0.65, 0.35),
                                                   (-0.1, 0.65, 0.35), (-0.1, 0.45, 0.35)], 60)), True),
    "vertical_circle": (closed_again(circle((0.0, 0.55, 0.25), 0.1, 250, "xz")), True),
    "near_edge": (polyline([(-0.25, 0.75, 0.1), (0.25, 0.75, 0.1)], 200), False),
    "revisit": (polyline([(0.0, 0.5, 0.2), (0.15, 0.6, 0.3), (0.0, 0.5, 0.2), (-0.15, 0.6, 0.1)], 80), False),
    # the arc the hand traces while joint 1 sweeps 60 -> 120 deg with the elbow (joint 4) at 110 deg,
    # 10 deg from its limit (Table II): a path one of its branches can follow only near that limit
    "near_elbow_limit": (None, False),
}


def elbow_arc(plant, n=200):
    """The hand's arc while joint 1 sweeps 60 -> 120 deg, joint 2 at 20 deg, the elbow (joint 4) at
    110 deg, 10 deg from its limit (Table II), the others at 0: [n, 3] m (float64)."""
    th = torch.zeros(n, 6, dtype=torch.float64)
    th[:, 0] = torch.linspace(math.radians(60), math.radians(120), n, dtype=torch.float64)
    th[:, 1], th[:, 3] = math.radians(20), math.radians(110)
    return plant.to(dtype=torch.float64).position(th)


def test_own_paths_are_continuous_and_accurate(small):
    """Every path in one call per path: both seeds, LA and MA; joint change between consecutive
    points <= 7 degrees for every seed, mean error <= 4 mm, closed paths and revisited points
    come back to the same configuration (<= 0.1 rad with this small network)."""
    _, learner, plant = small
    uplant = UnitPlant(plant)
    for name, (pts, closed) in PATHS.items():
        pts = elbow_arc(plant) if pts is None else pts
        assert bool(plant.rig.visible(pts.float()).all()) and bool(plant.in_box(pts.float()).all()), name
        assert is_closed(pts) == closed, name
        out = track_path(learner, uplant, plant.project(pts.float()), pts, ["la", "ma"], 1, True, TrackOptions(),
                         closed=closed)
        for c, (errors, theta, extra) in out.items():
            r = trajectory_report(errors, theta, extra, 1, pts, 1, closed)
            print(name, c, round(r["cartesian_mm"]["mean"], 3), round(r["max_joint_step_rad"], 3), r.get("closing_gap_rad"))
            assert r["max_joint_step_rad"] <= SEVEN_DEG and r["joint_steps_over_7deg"] == 0, (name, c, r["max_joint_step_rad"])
            assert r["cartesian_mm"]["mean"] <= 4.0, (name, c, r["cartesian_mm"]["mean"])
            assert r["limit_violations"] == 0.0
            if closed or revisits(pts):
                assert r["closing_gap_rad"] <= 0.1, (name, c, r["closing_gap_rad"])  # a 4x4x4 network, 3000 samples


def test_laps_repeat_the_configuration(small):
    _, learner, plant = small
    pts = circle((0.0, 0.55, 0.25), 0.12, 200, "xy")
    laps = 3
    out = track_path(learner, UnitPlant(plant), plant.project(pts.float()).repeat(laps, 1), pts.repeat(laps, 1), ["la"],
                     1, True, TrackOptions(), closed=True)
    errors, theta, extra = out["la"]
    r = trajectory_report(errors, theta, extra, 1, pts, laps, True)
    assert r["lap_drift_rad"] <= 0.1 and r["closing_gap_rad"] <= 0.1  # measured 0.058 and 0.05 (laps differ by J's estimate)
    assert r["max_joint_step_rad"] <= SEVEN_DEG


# ---------------------------------------------------------------- paths that force the start branch and the limits
def joint_arc(plant, fixed_deg, sweep_joint, sweep_deg, n=150):
    """The hand's path while one joint sweeps sweep_deg (from, to) and the others hold fixed_deg:
    [n, 3] m (float64)."""
    th = torch.tensor(fixed_deg, dtype=torch.float64).deg2rad().repeat(n, 1)
    th[:, sweep_joint] = torch.linspace(math.radians(sweep_deg[0]), math.radians(sweep_deg[1]), n, dtype=torch.float64)
    return plant.to(dtype=torch.float64).position(th)


def track_report(learner, plant, pts, criteria=("la", "ma", "mc"), **options):
    out = track_path(learner, UnitPlant(plant), plant.project(pts.float()), pts, list(criteria), 1, True,
                     TrackOptions(**options), closed=False)
    return {c: (trajectory_report(e, th, ex, 1, pts, 1, False), th, ex) for c, (e, th, ex) in out.items()}


def position_sigma3(plant, theta_rad):
    """The third singular value of the hand's position Jacobian d x / d theta [.., 3, 6] (m/rad)
    by central differences: 0 at a singular configuration."""
    p64, eye = plant.to(dtype=torch.float64), torch.eye(6, dtype=torch.float64)
    J = torch.stack([(p64.position(theta_rad + 1e-6 * eye[i]) - p64.position(theta_rad - 1e-6 * eye[i])) / 2e-6
                     for i in range(6)], -1)
    return torch.linalg.svdvals(J)[..., 2]


def test_a_path_along_a_joint_limit_keeps_its_branch_and_the_limits(small):
    """The hand's arc while joint 1 sweeps 60 -> 120 deg with the elbow (joint 4) at 118 deg, 2 deg
    from its limit (Table II): tracked with every criterion without a joint step over 7 degrees, a
    command outside the limits, a fresh coarse move or a missed point, at <= 0.5 mm."""
    _, learner, plant = small
    pts = joint_arc(plant, [0, 20, 0, 118, 0, 0], 0, (60, 120))
    assert bool(plant.rig.visible(pts.float()).all()) and bool(plant.in_box(pts.float()).all())
    for c, (r, theta, extra) in track_report(learner, plant, pts).items():
        print(c, r["cartesian_mm"]["mean"], r["max_joint_step_rad"], r["start_branch"]["reason_per_seed"])
        assert r["max_joint_step_rad"] <= SEVEN_DEG, (c, r["max_joint_step_rad"])
        assert r["limit_violations"] == 0.0 and r["coarse_moves"] == 0 and r["recovered_points"] == 0, c
        assert r["cartesian_mm"]["mean"] <= 0.5, (c, r["cartesian_mm"]["mean"])
        lo, hi = plant.lower.double(), plant.upper.double()
        assert bool(((theta >= lo - 1e-6) & (theta <= hi + 1e-6)).all()), c


def test_a_path_through_a_near_singular_configuration(small):
    """A straight segment through the hand position of a configuration whose position Jacobian is
    nearly singular (sigma_3 = 0.027 m/rad, 10x below the box's median: the elbow folded at its
    limit, the wrist aligned): the start branch's predicted path is conditioned within
    start_cond_ratio of the best candidate's, and the arm follows the segment smoothly."""
    _, learner, plant = small
    singular = torch.tensor([141, 5, -89, 117, 55, 4], dtype=torch.float64).deg2rad()
    assert float(position_sigma3(plant, singular)) < 0.03
    x0 = plant.to(dtype=torch.float64).position(singular)  # [0.293, 0.415, 0.488] m
    t = torch.linspace(0, 1, 120, dtype=torch.float64)[:, None]
    pts = x0 + (t - 0.95) * torch.tensor([0.12, 0.0, 0.0], dtype=torch.float64)  # it passes x0 at 95 %
    assert bool(plant.rig.visible(pts.float()).all()) and bool(plant.in_box(pts.float()).all())
    opt = TrackOptions()
    for c, (r, theta, extra) in track_report(learner, plant, pts).items():
        sb = r["start_branch"]
        print(c, r["cartesian_mm"]["mean"], r["max_joint_step_rad"], sb["predicted_cond_per_seed"], sb["reason_per_seed"])
        assert r["max_joint_step_rad"] <= SEVEN_DEG and r["coarse_moves"] == 0, (c, r["max_joint_step_rad"])
        assert r["cartesian_mm"]["mean"] <= 1.0, (c, r["cartesian_mm"]["mean"])
        assert all(cond < 1e3 for cond in sb["predicted_cond_per_seed"]), sb
        # the taken path is among the clear ones wherever one is clear
        for reason, viable in zip(sb["reason_per_seed"], sb["viable_per_seed"]):
            assert (viable > 0) == (not reason.startswith("no candidate")), (reason, viable)
    assert opt.start == "predict" and not opt.branch_change  # the defaults this test is about


def test_the_lab_arm_keeps_the_path_below_the_noise(small):
    """The line (Eq. 34) on the seeded imperfect arm (links +-3 mm, joint zeros +-1 deg, cameras
    +-5 mm / +-0.3 deg, 0.3 px noise, whole pixels): no joint step over 7 degrees, no coarse move,
    and where the arm really is lies closer to the path than one look's error; the same tracker
    told the sensor is exact (noise_px=0: Broyden from every sub-pixel move) does much worse."""
    from vmc_torch.imperfect import make_true_plant
    from vmc_torch.tasks import line_points

    _, learner, plant = small
    true = make_true_plant(plant, generator=torch.Generator().manual_seed(1234))
    pts = line_points(200)
    got = {}
    for name, opt in (("noisy", TrackOptions()), ("assumed exact", TrackOptions(noise_px=0.0))):
        uplant = UnitPlant(true, limiter=learner.limiter, generator=torch.Generator().manual_seed(0),
                           normaliser=plant.normaliser)
        out = track_path(learner, uplant, true.project(pts.to(true.dtype)), pts, ["la", "ma"], 1, True, opt)
        got[name] = {c: trajectory_report(e, th, ex, 1, pts, 1, False) for c, (e, th, ex) in out.items()}
    for c, r in got["noisy"].items():
        bad = got["assumed exact"][c]
        print(c, r["cartesian_mm"]["mean"], r["pixel_true"]["mean"], r["pixel"]["mean"], r["max_joint_step_rad"],
              "| assumed exact:", bad["cartesian_mm"]["mean"], bad["pixel_true"]["mean"], bad["max_joint_step_rad"])
        assert r["max_joint_step_rad"] <= SEVEN_DEG and r["coarse_moves"] == 0, (c, r["max_joint_step_rad"])
        assert r["pixel_true"]["mean"] <= 0.6 and r["cartesian_mm"]["mean"] <= 3.0, (c, r["pixel_true"]["mean"])
        assert r["pixel"]["mean"] <= 1.2  # seen: the look's own error (~0.8 px) on top
        assert bad["pixel_true"]["mean"] >= 2 * r["pixel_true"]["mean"], (c, bad["pixel_true"]["mean"])


class OneNeuron:
    """A learnt model with one neuron and two sub-clusters (the tracking's view of a learner:
    winner, its candidates theta^j + A^j (u - v^j)): both move joint i with image coordinate i
    (i < 3), theta_i = theta^j_i + (u_i - v^j_i); candidate 0 has theta_1 = 0.75, candidate 1
    theta_1 = -0.1 and theta_2 = 0.5."""

    n_seeds, K, anchor = 1, 1.0, True

    def __init__(self):
        A = torch.zeros(1, 1, 2, 6, 4, dtype=torch.float64)
        A[..., 0, 0] = A[..., 1, 1] = A[..., 2, 2] = 1.0  # joint i moves with image coordinate i (i < 3)
        theta = torch.zeros(1, 1, 2, 6, dtype=torch.float64)
        theta[0, 0, 0, 0], theta[0, 0, 1, 0], theta[0, 0, 1, 1] = 0.75, -0.1, 0.5
        self.state = {"theta": theta, "A": A, "v": torch.zeros(1, 1, 2, 4, dtype=torch.float64),
                      "count": torch.full((1, 1), 2)}

    def winner_live(self, u):
        return torch.zeros(u.shape[:-1], dtype=torch.long)

    def gather_neuron(self, key, mu):
        return self.state[key][0, mu]

    def trained_only(self, mask, mu):
        return mask

    def limit_scaled(self, theta, offset):
        return offset


def test_a_path_only_one_candidate_can_follow_is_started_in_it():
    """The image x1 goes 0 -> 0.4 (normalised): candidate 0 would take joint 1 from 0.75 to 1.15,
    past its limit, candidate 1 from -0.1 to 0.3. The prediction stops candidate 0 at its limit
    (room < 0.01) and leaves candidate 1 0.5 from every limit; the lazy arm, from beside candidate
    0, would choose candidate 0 and is overruled (reason: a joint limit)."""
    from vmc_torch.criteria import Candidates
    from vmc_torch.tracking import START_REASONS, branch_candidates, predict_paths, start_choice

    net, opt = OneNeuron(), TrackOptions()
    u = torch.zeros(101, 4, dtype=torch.float64)
    u[:, 0] = torch.linspace(0, 0.4, 101, dtype=torch.float64)
    th, A, mask, _ = branch_candidates(net, u[0].expand(1, 1, -1))
    big = torch.full((6,), 1.0, dtype=torch.float64)  # caps out of the way: the model's own steps
    room, cond, lost = predict_paths(net, u, th[:, 0], False, opt, big, big, big)
    assert float(room[0, 0]) < 0.01 and float(room[0, 1]) == pytest.approx(0.5, abs=1e-6)  # joint 2 at 0.5
    assert not bool(lost.any()) and torch.allclose(cond, torch.ones_like(cond))  # A's singular values: 1, 1, 1
    here = th[:, :, 0] + 0.01  # the arm beside candidate 0
    c = Candidates(th, th, A, mask, torch.ones(1, 1, 2, dtype=torch.float64), here)
    beta, reason, viable = start_choice(c, "la", room.unsqueeze(1), cond.unsqueeze(1), lost.unsqueeze(1), opt)
    assert int(beta) == 1 and START_REASONS[int(reason)] == "the criterion's choice would reach a joint limit"
    assert viable.tolist() == [[[False, True]]]
    # the same path from x1 = 0.4 back to 0 keeps both clear: the lazy arm's own choice stands
    room_b, cond_b, lost_b = predict_paths(net, u.flip(0), th[:, 0] - torch.tensor([0.4, 0, 0, 0, 0, 0], dtype=torch.float64),
                                           False, opt, big, big, big)
    beta, reason, _ = start_choice(c, "la", room_b.unsqueeze(1), cond_b.unsqueeze(1), lost_b.unsqueeze(1), opt)
    assert int(beta) == 0 and int(reason) == 0


def test_start_choice_hand_worked():
    """Three candidates, the criterion (a fixed score) prefers 0, then 1, then 2."""
    from vmc_torch.criteria import Candidates
    from vmc_torch.tracking import start_choice

    opt = TrackOptions(start_room_min=0.05, start_cond_ratio=1.5)
    th = torch.zeros(1, 1, 3, 6)
    c = Candidates(th, th, torch.zeros(1, 1, 3, 6, 4), torch.ones(1, 1, 3, dtype=torch.bool), torch.ones(1, 1, 3))
    crit = lambda cand: torch.tensor([[[0.0, 1.0, 2.0]]])  # noqa: E731

    def run(room, cond, lost=(False, False, False)):
        t = lambda v: torch.tensor([[list(v)]])  # noqa: E731
        beta, reason, _ = start_choice(c, crit, t(room).float(), t(cond).float(), t(lost), opt)
        return int(beta), int(reason)

    assert run((0.3, 0.3, 0.3), (10, 10, 10)) == (0, 0)  # the criterion's choice is clear
    assert run((0.01, 0.3, 0.3), (10, 10, 10)) == (1, 1)  # 0 reaches a limit: the next clear one
    assert run((0.3, 0.3, 0.3), (20, 10, 30)) == (1, 2)  # 0 nears a singular configuration (20 > 1.5 x 10)
    assert run((0.3, 0.3, 0.3), (10, 10, 10), (True, False, False)) == (1, 3)  # 0 leaves the answers
    assert run((0.01, 0.02, 0.03), (12, 11, 30)) == (1, 4)  # none clear: the best conditioned


# ---------------------------------------------------------------- metrics
def test_trajectory_metrics_on_a_known_configuration_path():
    P, S = 10, 2
    theta = torch.zeros(S, 2 * P, 6, dtype=torch.float64)
    theta[:, :, 0] = torch.linspace(0, 0.9, P).repeat(2)  # two laps of the same ramp
    theta[1, P + 3, 2] = 0.3  # seed 1, lap 2: one joint off by 0.3 rad at point 3
    k1 = torch.zeros(2, S, 2 * P, dtype=torch.float64)
    errors = {"cartesian_mm": k1 + 1.0, "pixel": k1 + 0.5, "angle_norm": k1, "outside": k1.bool(),
              "theta_final": theta, "robot_moves": torch.full((S, 2 * P), 2.0, dtype=torch.float64)}
    pts = torch.rand(P, 3, dtype=torch.float64)
    r = trajectory_report(errors, theta, {"coarse": torch.zeros(S, 2 * P, dtype=torch.bool)}, 1, pts, 2, True)
    assert r["lap_drift_rad"] == pytest.approx(0.3) and r["lap_drift_rad_per_seed"] == pytest.approx([0.0, 0.3])
    assert r["closing_gap_rad"] == pytest.approx(0.9)  # first vs last point
    assert r["max_joint_step_rad"] == pytest.approx(0.9)  # the jump back from 0.9 to 0 at the lap's start
    assert r["joint_steps_over_7deg"] == 2 + 2  # both seeds' lap jumps, seed 1's 0.3 up and down
    assert r["robot_moves_per_point"] == 2.0 and r["cartesian_mm"]["max"] == 1.0


def test_joint_steps_and_revisits():
    th = torch.tensor([[[0.0] * 6, [0.1] + [0.0] * 5, [0.1, 0.0, -0.2, 0, 0, 0]]])
    assert torch.allclose(joint_steps(th), torch.tensor([[0.1, 0.2]]))
    pts = torch.tensor([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 0, 0.0]])
    assert revisits(pts) == [(0, 3)]


def test_triangulate_recovers_world_points():
    from vmc_torch.plant import Plant

    plant = Plant.default(dtype=torch.float64)
    _, x, u = plant.sample_workspace(50, torch.Generator().manual_seed(0))
    assert torch.allclose(plant.triangulate(u, iters=30), x, atol=1e-6)


# ---------------------------------------------------------------- the entry point
def test_evaluate_image_space_csv_with_laps(small, tmp_path):
    ck, _, plant = small
    pts = circle((0.0, 0.55, 0.25), 0.08, 40, "xy")
    u = plant.project(pts.float()).double()
    path = tmp_path / "path_px.csv"
    path.write_text("x1,y1,x2,y2\n" + "\n".join(",".join(f"{v:.4f}" for v in row) for row in u.tolist()) + "\n")
    proc = run("vmc_torch.evaluate", [f"checkpoint={ck}", "task=csv", f"task.path={path}", "task.space=image",
                                      "task.laps=2", "fine_steps=1", "online=true", f"hydra.run.dir={tmp_path}"], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["closed"] and r["laps"] == 2 and r["tracking"]["mode"] == "track" and r["eval_seconds"] > 0
    for c in ("la", "ma", "mc"):
        b = r["tasks"]["csv"][c]
        assert {"cartesian_mm", "pixel", "max_joint_step_rad", "joint_steps_over_7deg", "closing_gap_rad",
                "lap_drift_rad", "limit_violations", "robot_moves_per_point"} <= set(b)
        assert set(b["cartesian_mm"]) >= {"mean", "median", "p99", "max", "std_over_seeds", "per_seed"}
    assert r["tasks"]["csv"]["la"]["cartesian_mm"]["mean"] < 4.0
    rows = (tmp_path / "trajectory_csv_la.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 * 40
    assert (tmp_path / "figures" / "trajectory_csv_3d.png").is_file()
    assert (tmp_path / "figures" / "trajectory_csv_joints.png").is_file()
    events = list((tmp_path / "tb").glob("events.out.tfevents.*"))  # the same figures in TensorBoard
    assert events and max(e.stat().st_size for e in events) > 10_000


BAD = [
    ("0.0,0.5,0.2\nnan,0.5,0.2\n", "world", "non-finite"),
    ("0.0,0.5,0.2\n0.1,abc,0.2\n", "world", "non-numeric"),
    ("0.0,0.5\n", "world", "expected 3 columns"),
    ("0.0,0.5,0.2\n0.0,0.5,2.0\n", "world", "outside the workspace box"),
    ("x1,y1,x2,y2\n100,100,100\n", "image", "expected 4 columns"),
    ("x1,y1,x2,y2\n100,100,100,900\n", "image", "outside the images"),
    ("x1,y1,x2,y2\n100,100,inf,90\n", "image", "non-finite"),
]


@pytest.mark.parametrize("content,space,needle", BAD)
def test_bad_paths_are_refused(tmp_path, content, space, needle):
    from vmc_torch.errors import DataError
    from vmc_torch.plant import Plant
    from vmc_torch.tasks import csv_points

    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(DataError, match=needle):
        csv_points(path, Plant.default(), space)


def test_a_target_the_cameras_cannot_see_is_refused(tmp_path):
    from vmc_torch.errors import DataError
    from vmc_torch.plant import Plant
    from vmc_torch.tasks import csv_points

    plant = Plant.default()
    g = torch.stack(torch.meshgrid(*[torch.linspace(float(a), float(b), 9) for a, b in zip(plant.box_lo, plant.box_hi)],
                                   indexing="ij"), -1).reshape(-1, 3)
    hidden = g[~plant.rig.visible(g)]
    if hidden.numel() == 0:
        pytest.skip("the whole box is visible with this rig")
    path = tmp_path / "hidden.csv"
    path.write_text("x,y,z\n" + ",".join(f"{v:.4f}" for v in hidden[0].tolist()) + "\n")
    with pytest.raises(DataError, match="not visible"):
        csv_points(path, plant)


def test_a_bad_path_is_one_line_and_writes_nothing(small, tmp_path):
    ck, _, _ = small
    path = tmp_path / "bad.csv"
    path.write_text("0.0,0.5,0.2\nnan,0.5,0.2\n")
    proc = run("vmc_torch.evaluate", [f"checkpoint={ck}", "task=csv", f"task.path={path}", f"hydra.run.dir={tmp_path}"],
               tmp_path)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "non-finite" in lines[0], proc.stderr[-1500:]
    assert not (tmp_path / "results.json").exists() and not list(tmp_path.glob("trajectory_*.csv"))
