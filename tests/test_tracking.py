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
