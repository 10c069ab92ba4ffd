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
    assert out["seen"] >= n // 2
    assert float(out["mm"].max()) < 1e-3  # pybullet's link state = vmc_torch's FK (mm)
    assert float(out["px"].mean()) <= 0.3 and float(out["px"].max()) <= 1.0, out["px"]
    assert plant.scene.renders == 2 * n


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
