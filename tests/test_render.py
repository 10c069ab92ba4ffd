"""The rendered plant (vmc_torch.render): pybullet renders the arm and the LED; the measured
centroid must agree with vmc_torch's own FK + Tsai projection, occlusion must give no number."""
import math

import pytest
import torch

pytest.importorskip("pybullet", reason="the rendered plant needs the [sim] extra (pybullet)")

from vmc_torch.camera import StereoRig  # noqa: E402
from vmc_torch.render import RenderedPlant, RenderedUnitPlant, arm_config, check_against_model, with_led  # noqa: E402


def default_camera(kappa1=None):
    cfg = StereoRig.default().to_config()
    if kappa1 is not None:
        for c in cfg["cameras"]:
            c["kappa1"] = kappa1
    return cfg


@pytest.fixture(scope="module")
def powercube():
    return RenderedPlant.build(arm_config("powercube"), default_camera(), {}, dtype=torch.float64)


@pytest.mark.parametrize("arm,n", [("powercube", 40), ("iiwa", 16), ("panda", 8)])
def test_centroid_matches_fk_and_tsai(arm, n):
    # pybullet parses the URDF and renders: the centroid is an independent measurement of where
    # robot.py + camera.py say the LED is (the half-pixel convention alone is a 0.7 px error)
    plant = RenderedPlant.build(arm_config(arm), default_camera(), {}, dtype=torch.float64)
    out = check_against_model(plant, n, torch.Generator().manual_seed(3))
    # n seen configurations compared (drawn until then); every draw up to the n-th seen one counted
    assert out["seen"] == n == out["px"].numel() and n <= out["drawn"] <= plant.looks
    assert plant.looks - plant.unseen >= n and out["drawn"] - n <= plant.unseen
    assert float(out["mm"].max()) < 1e-3  # pybullet's link state = vmc_torch's FK (mm)
    assert float(out["px"].mean()) <= 0.3 and float(out["px"].max()) <= 1.0, out["px"]
    assert plant.scene.renders == 2 * plant.looks


def test_kappa1_is_applied_to_the_measurement(powercube):
    # the same images measured with and without the rig's kappa1: Tsai's x_u = x_d (1 + kappa1 r_d^2)
    # must hold between them exactly (a distortion of the wrong sign or size breaks it), and the
    # distortion-free measurement must match the distortion-free projection
    flat = RenderedPlant.build(arm_config("powercube"), default_camera(0.0), {}, dtype=torch.float64)
    theta = flat.model.sample_where(10, flat.model.valid, torch.Generator().manual_seed(4))[0]
    u, _, seen = powercube.look(theta)
    u0, x, seen0 = flat.look(theta)
    assert bool((seen == seen0).all()) and int(seen.sum()) >= 5
    with torch.no_grad():
        analytic = flat.model.rig.project(x)
    assert float((u0 - analytic)[seen].norm(dim=-1).max()) < 1.0
    for k, cam in enumerate(powercube.rig.cameras):
        centre = torch.stack([cam.cx, cam.cy]).detach().to(torch.float64)
        r_d = 0.01 * (u[seen][:, 2 * k:2 * k + 2] - centre).norm(dim=-1)  # mm (10 um pixels)
        r_u = 0.01 * (u0[seen][:, 2 * k:2 * k + 2] - centre).norm(dim=-1)
        assert torch.allclose(r_u, r_d * (1 + 0.01 * r_d ** 2), rtol=1e-9)
        assert float((r_u - r_d).max()) > 0.002  # > 0.2 px somewhere: the test sees distortion


def test_led_inside_the_arm_is_never_seen():
    # at the tool's origin the LED sits inside the PowerCube's 1.5 cm tool sphere: no pixels, NaN
    robot = dict(arm_config("powercube"), led_offset=[0.0, 0.0, 0.0])
    plant = RenderedPlant.build(robot, default_camera(), {}, render_cfg={"led_radius": 0.01}, dtype=torch.float64)
    theta = plant.model.sample_where(6, plant.model.valid, torch.Generator().manual_seed(0))[0]
    u, x, seen = plant.look(theta)
    assert not bool(seen.any()) and bool(torch.isnan(u).all())
    assert plant.unseen_share == 1.0
    assert torch.isfinite(x).all()  # where the LED is stays known (pybullet's link state)


def test_out_of_frame_is_not_seen(powercube):
    # the zero configuration points the arm straight up: the LED above the images' top edge
    theta = torch.zeros(1, 6, dtype=torch.float64)
    x = powercube.model.position(theta)
    assert not bool(powercube.model.rig.visible(x).all())
    u, _, seen = powercube.look(theta)
    assert not bool(seen.any()) and bool(torch.isnan(u).all())


def test_batch_shapes_and_unit_plant(powercube):
    theta = powercube.model.sample_where(6, powercube.model.valid, torch.Generator().manual_seed(1))[0]
    u, x, seen = powercube.look(theta.view(2, 3, 6))
    assert u.shape == (2, 3, 4) and x.shape == (2, 3, 3) and seen.shape == (2, 3)
    uplant = RenderedUnitPlant(powercube)
    v, x2 = uplant.observe(powercube.normaliser.theta_to_unit(theta))
    assert torch.allclose(x2, x.view(6, 3))
    assert torch.allclose(powercube.normaliser.u_from_unit(v)[seen.view(-1)], u.view(6, 4)[seen.view(-1)])


def test_sample_workspace_keeps_only_seen(powercube):
    theta, x, u = powercube.sample_workspace(5, torch.Generator().manual_seed(2))
    assert theta.shape == (5, 6) and torch.isfinite(u).all()
    assert float((u - powercube.model.image(theta)).norm(dim=-1).max()) < 1.0


def test_position_control_with_gravity_sags():
    # under gravity the motors leave a controller error: achieved joints differ from the command,
    # and the kinematic default puts the arm exactly where it is told
    robot = arm_config("iiwa")
    theta = torch.tensor([[0.2, 0.8, 0.1, -1.0, 0.2, 0.5]], dtype=torch.float64)
    kin = RenderedPlant.build(robot, default_camera(), {}, dtype=torch.float64)
    pos = RenderedPlant.build(robot, default_camera(), {}, dtype=torch.float64,
                              render_cfg={"control": "position", "max_force": 60.0})
    q = kin.robot.full_angles(theta)[0].tolist()
    assert kin.scene.set_joints(q) == pytest.approx(q, abs=1e-12)
    achieved = pos.scene.set_joints(q)
    err = max(abs(a - b) for a, b in zip(achieved, q))
    assert 1e-4 < err < 0.3, err
    assert math.isfinite(err)


def test_with_led_makes_mesh_paths_absolute(tmp_path):
    path = with_led(arm_config("panda")["urdf"], "panda_grasptarget", [0, 0, 0.03], tmp_path)
    text = path.read_text()
    assert "package://" not in text and 'filename="meshes' not in text
    assert '<link name="led"/>' in text


def test_unit_plant_marks_the_rows_an_unseen_look_touched(powercube):
    # row 1 points the arm straight up (out of frame): its look gets a stand-in and is marked, and
    # a probe (2-D look) near row 2 that is unseen marks row 2 only
    seen_theta = powercube.sample_workspace(2, torch.Generator().manual_seed(5))[0]
    theta = torch.stack([seen_theta[0], torch.zeros(6, dtype=torch.float64), seen_theta[1]]).unsqueeze(0)  # [1, 3, 6]
    uplant = RenderedUnitPlant(powercube)
    unit = powercube.normaliser.theta_to_unit(theta)
    uplant.track((1, 3))
    v, x = uplant.observe(unit)
    assert torch.isfinite(v).all()
    assert uplant.tainted.tolist() == [[False, True, False]]
    probe = unit[0, 2:3].clone()
    probe[0, 0] = probe[0, 0] + 0.01
    uplant.track((1, 3))
    uplant.observe(unit)
    assert uplant.tainted.tolist() == [[False, True, False]]
    powercube.scene.min_fill, fill = 1.01, powercube.scene.min_fill  # every look unseen
    try:
        uplant.observe(probe)
    finally:
        powercube.scene.min_fill = fill
    assert uplant.tainted.tolist() == [[False, True, True]]


def test_isolated_targets_on_the_rendered_plant(powercube):
    # the model-based reference with the exact model: the rendered targets are reached to well
    # under a pixel of the LED's measured position (the centroid check's size), lost targets counted
    from vmc_torch.learners import build_learner
    from vmc_torch.render import evaluate_isolated_rendered

    learner = build_learner("ibvs", 1, 1, 6, "cpu", torch.float64)
    learner.init_state([torch.Generator().manual_seed(0)])
    learner.set_model(powercube.model)
    errors, info = evaluate_isolated_rendered(learner, powercube, 8, ["la"], 3, seed=7)
    kept = errors["la"]["pixel"].shape[-1]
    assert kept == round(8 * (1 - info["targets_lost_share"]["la"]))
    assert kept >= 4
    assert float(errors["la"]["pixel"][-1].mean()) < 1.0
    assert float(errors["la"]["cartesian_mm"][-1].mean()) < 3.0


def test_calibration_detections_are_the_measured_centroids(powercube):
    from vmc_torch.render import calibration_detections

    xw, uv = calibration_detections(powercube, 6, torch.Generator().manual_seed(8))
    assert xw.shape == (6, 3) and uv.shape == (2, 6, 2)
    with torch.no_grad():
        analytic = torch.stack([c.project(xw) for c in powercube.rig.cameras])
    assert float((uv - analytic).norm(dim=-1).max()) < 1.0


# ---------------------------------------------------------------- occlusion along a path
class Shifted:
    """A plant whose projection is 20 px off in every coordinate (the hiding plant's twin)."""

    def __init__(self, plant):
        self.base = plant

    def __getattr__(self, name):
        return getattr(self.base, name)

    def project(self, x):
        return self.base.project(x) + 20.0


class HidingPlant:
    """The analytic plant whose LED is hidden wherever the arm puts it in columns [lo, hi) of the
    left image; the stand-in the unit plant then gives is 20 px off in every coordinate, so a
    tracker that used an unseen look as a number would be thrown off by it."""

    def __init__(self, plant, lo: float, hi: float):
        self.base, self.lo, self.hi = plant, lo, hi
        self.model = Shifted(plant)

    def __getattr__(self, name):
        return getattr(self.base, name)

    def hidden(self, u):
        return (u[..., 0] >= self.lo) & (u[..., 0] < self.hi)

    def look(self, theta):
        x = self.base.position(theta)
        u = self.base.project(x)
        seen = ~self.hidden(u)
        return torch.where(seen.unsqueeze(-1), u, torch.full_like(u, math.nan)), x, seen


def hiding_line(lo=150.0, hi=190.0, n=60):
    from vmc_torch.plant import Plant
    from vmc_torch.tasks import line_points

    plant = Plant.default(dtype=torch.float64)
    x = line_points(n).to(torch.float64)  # the left image's column falls from 249 to 66 px along it
    fake = HidingPlant(plant, lo, hi)
    return plant, fake, x, plant.project(x)


def test_a_path_drops_the_points_an_unseen_look_touched():
    # the model-based reference (exact model): every reach lands on its target, so the points whose
    # target is hidden (and only those, up to one point each side of the band) are dropped, and the
    # kept points' error is the exact model's (~0 px), not the 20 px-off stand-in's 40 px
    from vmc_torch.learners import build_learner
    from vmc_torch.tracking import TrackOptions, track_path, trajectory_report

    plant, fake, x, u = hiding_line()
    learner = build_learner("ibvs", 1, 1, 6, "cpu", torch.float64)
    learner.init_state([torch.Generator().manual_seed(0)])
    learner.set_model(plant)
    uplant = RenderedUnitPlant(fake)
    errors, theta, extra = track_path(learner, uplant, u, x, ["la"], 1, True, TrackOptions(mode="reach"))["la"]
    inside = fake.hidden(u)
    assert 10 <= int(inside.sum()) <= 30
    unseen = extra["unseen"][0]
    assert bool(unseen[inside].all())
    assert int((unseen & ~inside).sum()) <= 2  # a reach's first move may pass through the band
    r = trajectory_report(errors, theta, extra, 1, x, 1, False)
    assert r["occlusion"]["points_kept"] == int((~unseen).sum())
    assert r["occlusion"]["points_dropped_share"] == pytest.approx(float(unseen.double().mean()))
    assert r["pixel"]["mean"] < 0.01 and r["pixel"]["max"] < 0.05


@pytest.fixture(scope="module")
def small_sc():
    """A 1-seed sc on a 4x4x4 lattice, 3000 samples of the analytic plant (a few seconds)."""
    from vmc_torch import pipeline
    from vmc_torch.plant import Plant

    plant = Plant.default(dtype=torch.float64)
    return pipeline.train(plant, {"name": "sc", "lattice": [4, 4, 4]}, [0], 3000, workers=1).learner


def test_the_tracker_carries_its_estimate_through_unseen_looks(small_sc):
    # tracking mode: through the hidden band where the arm is seen is the estimate's prediction (the
    # 20 px-off stand-in, used as a number, throws the arm 6-97 px off the path there and corrupts
    # Broyden's J: 7.7 px at the first point after the band, measured), so the arm really stays
    # near the path in the band and is back on it right after
    from vmc_torch.tracking import TrackOptions, track_path, trajectory_report

    plant, fake, x, u = hiding_line()
    errors, theta, extra = track_path(small_sc, RenderedUnitPlant(fake), u, x, ["la"], 1, False, TrackOptions())["la"]
    unseen, inside = extra["unseen"][0], fake.hidden(u)
    assert bool(unseen[inside].all()) and int((unseen & ~inside).sum()) <= 3
    after = torch.arange(u.shape[0]) > int(inside.nonzero().max())
    assert float(errors["pixel"][1, 0][after].max()) < 0.5
    # where the arm really is, unseen: dead reckoning on J drifts (0.2 to 11 px over 12 points)
    assert float(extra["pixel_true"][0][inside].mean()) < 8.0
    r = trajectory_report(errors, theta, extra, 1, x, 1, False)
    assert r["pixel"]["max"] < 0.5 and r["occlusion"]["points_kept"] == int((~unseen).sum())


def test_online_learning_undoes_a_trial_with_an_unseen_look(small_sc):
    # sim2real's online trials on a plant that sees nothing: every trial's adapt is undone, the
    # network is bit for bit the trained one; on one that sees everything, adapt changes it
    from vmc_torch.sim2real import online_trials

    plant = Plant_default()
    for lo, hi, changed in ((-1e9, 1e9, False), (1e9, 1e9, True)):
        learner = small_sc.with_options()
        before = learner.state_dict()
        state = {}
        online_trials(learner, RenderedUnitPlant(HidingPlant(plant, lo, hi)), 6, "la", state, 0)
        same = all(torch.equal(before[k], learner.state[k]) for k in before)
        assert same != changed
        assert state["undone"] == (0 if changed else 6) and state["seed_trials"] == 6


def Plant_default():
    from vmc_torch.plant import Plant

    return Plant.default(dtype=torch.float64)


def test_sim2real_through_the_rendered_plant():
    # a tiny run end to end (~3,000 renders): the cameras pybullet renders with are placed 5 mm /
    # 0.3 deg off the nominal rig (eyes 21 and 24 mm off); calibrating from the rendered detections
    # recovers them (0.4 / 0.2 mm measured), and every figure is over targets and points whose
    # looks were all seen, next to ibvs on the same calibrated model
    from vmc_torch.sim2real import Settings, report_markdown, sim2real

    s = Settings(real="rendered", n_train=1500, n_targets=6, n_path=12, trials=(0, 4), n_calib=50, max_fine=2,
                 modes=("adapt",))
    out = sim2real(s, dtype=torch.float64, log=lambda *a: None)
    for cam in out["calibration"]["cameras"]:
        assert cam["nominal_param_err"]["eye_mm"] > 15.0
        assert cam["param_err"]["eye_mm"] < 2.0 and cam["heldout_px"]["mean"] < 0.4
    assert out["calibration"]["gap_cal_px"] < 0.3 < out["calibration"]["gap_px"]
    rows = out["rows"]["adapt"]
    assert [r["trials"] for r in rows] == [0, 4]
    for r in rows + [out["reference_ibvs"]]:
        assert 0 <= r["targets_lost_share"] < 1 and 0 <= r["line_points_dropped_share"] < 1
        assert math.isfinite(r["fine1_px"]) and math.isfinite(r["circle_px"])
    assert 0 <= rows[1]["trials_undone_share"] <= 1
    assert out["reference_ibvs"]["final_px"] < 1.0  # the exact arm, a calibrated rig: IBVS converges
    assert out["rendered"]["renders"] > 0 and out["rendered"]["looks"] * 2 == out["rendered"]["renders"]
    assert "ibvs" in report_markdown(out)


def test_evaluate_a_path_on_the_rendered_plant(tmp_path):
    # the entry points end to end: a tiny network whose end point is the LED, then an ellipse on the
    # rendered plant; results.json gives the points kept and dropped, and the errors are over the
    # kept ones only (the CSV has every point: the arm went there)
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}

    def run(module, *args):
        proc = subprocess.run([sys.executable, "-m", module, *args], cwd=tmp_path, capture_output=True, text=True,
                              timeout=300, env=env)
        assert proc.returncode == 0, proc.stderr[-2000:]

    run("vmc_torch.train", "model=sc", "n_seeds=1", "data.n_train=1500", "model.lattice=[4,4,4]", "eval.n_test=20",
        "plant.led_offset=[0,0,0.03]", "compile=false", "workers=1", "log.progress=false", "log.figures=false",
        "log.tensorboard=false", f"hydra.run.dir={tmp_path / 'train'}")
    run("vmc_torch.evaluate", f"checkpoint={tmp_path / 'train' / 'checkpoint.safetensors'}", "deploy=rendered",
        "task=ellipse", "task.n_points=24", "criterion=la", f"hydra.run.dir={tmp_path / 'eval'}")
    out = json.loads((tmp_path / "eval" / "results.json").read_text())
    occ = out["tasks"]["ellipse"]["la"]["occlusion"]
    assert occ["points_kept"] == round(24 * (1 - occ["points_dropped_share"])) and occ["points_kept"] >= 1
    assert out["deploy"]["points_dropped_share"] == {"la": occ["points_dropped_share"]}
    assert "unseen_note" not in out["deploy"] and out["deploy"]["renders"] == 2 * out["deploy"]["looks"]
    rows = (tmp_path / "eval" / "trajectory_ellipse_la.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 24
