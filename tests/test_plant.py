"""Tests of the plant (vmc_torch/plant): the DESIGN.md Python API, the fast path against the
differentiable rig and pytorch-kinematics, sampling, normalisation, sensor noise, gradients,
another URDF, and bad input. Fast: a few seconds on a 2-core CPU."""
from __future__ import annotations

import itertools
import math
import re
from pathlib import Path

import pytest
import pytorch_kinematics as pk
import torch
import yaml

from vmc_torch.camera import FrozenRig, StereoRig
from vmc_torch.errors import CameraError, ConfigError, RobotError
from vmc_torch.normalise import Normaliser
from vmc_torch.paths import conf_dir
from vmc_torch.plant import BOX_HI, BOX_LO, Plant, SensorNoise
from vmc_torch.robot import Robot

F32, F64 = torch.float32, torch.float64
ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "tiny_arm.urdf"
TABLE_II_DEG = [(-160, 160), (-95, 95), (-160, 160), (-50, 120), (-90, 90), (-120, 120)]
ROBOT_CFG = {"urdf": "powercube.urdf", "end_link": "tool"}


def camera_cfg() -> dict:
    return yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module")
def p64():
    return Plant.default(dtype=F64)


@pytest.fixture(scope="module")
def p32():
    return Plant.default(dtype=F32)


def box_corners(plant):
    lo, hi = plant.box_lo.tolist(), plant.box_hi.tolist()
    return torch.tensor(list(itertools.product(*zip(lo, hi))), dtype=plant.dtype)


def points_around_box(plant, n=20_000, seed=1):
    """Uniform points in the box grown by 0.6 m on every side (many outside an image; some behind
    the cameras, which sit at y = 1.9 m)."""
    g = gen(seed)
    lo, hi = plant.box_lo - 0.6, plant.box_hi + 0.6
    hi = hi.clone()
    hi[1] = 2.5  # past the eyes: z_c < 0 for some points
    return lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=plant.dtype)


# ---------------------------------------------------------------------------------------------
# the API and its shapes
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F32, F64])
@pytest.mark.parametrize("lead", [(), (7,), (2, 5), (0,), (2, 1, 3)])
def test_api_shapes_any_leading_batch(p32, p64, dtype, lead):
    plant = p32 if dtype == F32 else p64
    theta = plant.lower + (plant.upper - plant.lower) * torch.rand(*lead, 6, generator=gen(), dtype=dtype)
    x = plant.position(theta)
    u = plant.image(theta)
    assert x.shape == (*lead, 3) and x.dtype == dtype
    assert u.shape == (*lead, 4) and u.dtype == dtype
    assert plant.rig.project(x).shape == (*lead, 4)
    assert plant.project(x).shape == (*lead, 4)
    for mask in (plant.rig.visible(x), plant.view.visible(x), plant.in_box(x), plant.valid(x)):
        assert mask.shape == lead and mask.dtype == torch.bool
    assert plant.observe(theta).shape == (*lead, 4)
    assert plant.normaliser.theta_to_unit(theta).shape == (*lead, 6)
    assert plant.normaliser.u_to_unit(u).shape == (*lead, 4)
    assert torch.isfinite(x).all() and torch.isfinite(u).all()


@pytest.mark.parametrize("dtype", [F32, F64])
def test_limits_are_table_ii(p32, p64, dtype):
    plant = p32 if dtype == F32 else p64
    lo = torch.tensor([math.radians(a) for a, _ in TABLE_II_DEG], dtype=F64)
    hi = torch.tensor([math.radians(b) for _, b in TABLE_II_DEG], dtype=F64)
    assert plant.lower.shape == (6,) and plant.upper.shape == (6,)
    assert plant.lower.dtype == dtype and plant.upper.dtype == dtype
    tol = 1e-15 if dtype == F64 else 1e-6
    torch.testing.assert_close(plant.lower.to(F64), lo, rtol=0, atol=tol)
    torch.testing.assert_close(plant.upper.to(F64), hi, rtol=0, atol=tol)
    assert plant.n_joints == 6


def test_default_plant_is_the_paper_setup(p64):
    assert isinstance(p64.robot.chain, pk.SerialChain)
    assert p64.robot.end_link == "tool"
    assert p64.box_lo.tolist() == list(BOX_LO) and p64.box_hi.tolist() == list(BOX_HI)
    assert isinstance(p64.rig, StereoRig) and isinstance(p64.view, FrozenRig)
    assert p64.rig.image_size.tolist() == [320, 240, 320, 240]
    # §5.1: the whole Cartesian workspace is visible in both cameras
    assert p64.rig.visible(box_corners(p64)).all()
    assert p64.valid(box_corners(p64)).all()
    assert "workspace box" in p64.describe()


@pytest.mark.parametrize("dtype", [F32, F64])
def test_position_matches_pytorch_kinematics(p32, p64, dtype):
    plant = p32 if dtype == F32 else p64
    theta = plant.sample_joints(500, gen(3))
    ref = plant.robot.chain.forward_kinematics(plant.robot.full_angles(theta)).get_matrix()[:, :3, 3]
    tol = 1e-12 if dtype == F64 else 2e-6
    torch.testing.assert_close(plant.position(theta), ref, rtol=0, atol=tol)
    torch.testing.assert_close(plant.position(theta), plant.robot.chain_position(theta), rtol=0, atol=tol)


# ---------------------------------------------------------------------------------------------
# the fast path agrees with the differentiable rig
# ---------------------------------------------------------------------------------------------
def test_fast_image_equals_differentiable_rig(p64):
    theta = p64.sample_joints(20_000, gen(4))
    u_fast = p64.image(theta)
    u_rig = p64.rig.project(p64.position(theta))
    err = (u_fast - u_rig).abs().max().item()
    assert err < 1e-9, f"fast path differs from StereoRig.project by {err:g} px"
    # also on the points that matter: those seen in both images inside the box
    theta, x, u = p64.sample_workspace(2000, generator=gen(5), chunk=131072)
    assert (u - p64.rig.project(x)).abs().max().item() < 1e-9


def test_fast_image_float32_close_to_float64(p32, p64):
    theta = p64.sample_workspace(2000, generator=gen(6), chunk=131072)[0]
    u32 = p32.image(theta.to(F32))
    assert u32.dtype == F32
    assert (u32.to(F64) - p64.image(theta)).abs().max().item() < 0.05  # px


def test_fast_visible_equals_rig_visible(p64):
    x = points_around_box(p64)
    fast, slow = p64.view.visible(x), p64.rig.visible(x)
    assert torch.equal(fast, slow)
    # the sample is a real test: both outcomes occur, and points behind the cameras are refused
    assert 0.1 < fast.double().mean().item() < 0.9
    behind = x[:, 1] > 2.0
    assert behind.any() and not fast[behind].any()


def test_valid_is_box_and_both_images(p64):
    x = points_around_box(p64, seed=2)
    assert torch.equal(p64.valid(x), p64.in_box(x) & p64.rig.visible(x))
    inside = p64.in_box(x)
    assert torch.equal(inside, ((x >= p64.box_lo) & (x <= p64.box_hi)).all(-1))
    # valid projects only the points in the box: a box larger than the images has both outcomes inside it
    big = Plant(p64.robot, p64.rig, (p64.box_lo - 0.3).tolist(), (p64.box_hi + 0.3).tolist())
    seen, inside = big.rig.visible(x), big.in_box(x)
    assert seen[inside].any() and not seen[inside].all() and not inside.all()
    assert torch.equal(big.valid(x), inside & seen) and torch.equal(big.valid(x.view(-1, 5, 3)), (inside & seen).view(-1, 5))


def test_project_is_the_frozen_rig(p64):
    x = points_around_box(p64, n=500, seed=3)
    assert torch.equal(p64.project(x), p64.view.project(x))


def test_float64_plant_keeps_float64_camera_parameters():
    plant = Plant.default(dtype=F64)
    rig = StereoRig.default(dtype=F64)
    theta = plant.sample_joints(1000, gen(7))
    x = plant.position(theta)
    assert (plant.image(theta) - rig.project(x)).abs().max().item() < 1e-9


def test_plant_to_leaves_the_source_plant_alone():
    plant = Plant.default(dtype=F64)
    other = plant.to(dtype=F32)
    assert other.dtype == F32 and other.image(other.sample_joints(4, gen())).dtype == F32
    assert plant.rig.cameras[0].rx.dtype == F64
    assert other.rig is not plant.rig


def test_plant_to_converts(p64):
    plant = Plant.default(dtype=F64)
    other = plant.to(dtype=F32)
    theta = plant.sample_joints(100, gen(8))
    assert other.dtype == F32 and other.lower.dtype == F32
    u32 = other.image(theta.to(F32))
    assert u32.dtype == F32
    assert (u32.to(F64) - plant.image(theta)).abs().max().item() < 0.05


# ---------------------------------------------------------------------------------------------
# sampling
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F32, F64])
def test_sample_workspace_contract(p32, p64, dtype):
    plant = p32 if dtype == F32 else p64
    n = 3000
    theta, x, u = plant.sample_workspace(n, generator=gen(9))
    assert theta.shape == (n, 6) and x.shape == (n, 3) and u.shape == (n, 4)
    assert theta.dtype == x.dtype == u.dtype == dtype
    assert ((theta >= plant.lower) & (theta <= plant.upper)).all()
    assert plant.in_box(x).all()
    assert ((x >= plant.box_lo) & (x <= plant.box_hi)).all()
    assert plant.rig.visible(x).all() and plant.view.visible(x).all()
    size = plant.rig.image_size
    assert ((u >= 0) & (u <= size)).all()
    tol = dict(rtol=0, atol=1e-12) if dtype == F64 else dict(rtol=0, atol=1e-5)
    torch.testing.assert_close(x, plant.position(theta), **tol)
    tol = dict(rtol=0, atol=1e-9) if dtype == F64 else dict(rtol=0, atol=2e-3)
    torch.testing.assert_close(u, plant.image(theta), **tol)
    # spread over the box, not one corner of it
    assert (x.max(0).values - x.min(0).values > 0.6 * (plant.box_hi - plant.box_lo)).all()


def test_sample_workspace_reproducible(p64):
    a = p64.sample_workspace(1000, generator=gen(11), chunk=65536)
    b = p64.sample_workspace(1000, generator=gen(11), chunk=65536)
    c = p64.sample_workspace(1000, generator=gen(12), chunk=65536)
    for s, t in zip(a, b):
        assert torch.equal(s, t)
    for s, t in zip(a, c):
        assert not torch.equal(s, t)


def test_sample_workspace_more_than_one_chunk(p64):
    theta, x, u = p64.sample_workspace(500, generator=gen(13), chunk=4096)  # ~115 kept per chunk
    assert theta.shape == (500, 6) and p64.valid(x).all()
    assert len({tuple(r) for r in theta.tolist()}) == 500  # no draw used twice


def test_workspace_fraction_about_three_percent(p32, capsys):
    fraction = p32.workspace_fraction(100_000, generator=gen(14))
    with capsys.disabled():
        print(f"\nworkspace fraction (PowerCube, default rig, Table II box): {100 * fraction:.2f} %")
    assert 0.015 < fraction < 0.05
    assert p32.workspace_fraction(5000, gen(15)) == p32.workspace_fraction(5000, gen(15))


@pytest.mark.parametrize("n", [0, -3, 2.5])
def test_sample_workspace_bad_n(p64, n):
    with pytest.raises(ConfigError, match="n >= 1"):
        p64.sample_workspace(n, generator=gen())


def test_workspace_fraction_zero_draws_refused(p64):
    with pytest.raises(ConfigError):
        p64.workspace_fraction(0)


def test_sample_joints_within_limits(p64):
    theta = p64.sample_joints(20_000, gen(15))
    assert theta.shape == (20_000, 6)
    assert ((theta >= p64.lower) & (theta <= p64.upper)).all()
    span = p64.upper - p64.lower
    assert ((theta.max(0).values - theta.min(0).values) > 0.99 * span).all()


# ---------------------------------------------------------------------------------------------
# normalisation (paper §5.1)
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [F32, F64])
def test_normaliser_round_trips(p32, p64, dtype):
    plant = p32 if dtype == F32 else p64
    n = plant.normaliser
    theta, x, u = plant.sample_workspace(500, generator=gen(16), chunk=65536)
    tol = dict(rtol=0, atol=1e-12 if dtype == F64 else 1e-5)
    t_unit = n.theta_to_unit(theta)
    assert (t_unit.abs() <= 1 + 1e-6).all()
    torch.testing.assert_close(n.theta_from_unit(t_unit), theta, **tol)
    u_unit = n.u_to_unit(u)
    assert (u_unit.abs() <= 1).all()
    tol = dict(rtol=0, atol=1e-10 if dtype == F64 else 1e-4)
    torch.testing.assert_close(n.u_from_unit(u_unit), u, **tol)
    assert n.theta_to_unit(theta).dtype == dtype and n.u_to_unit(u).dtype == dtype


@pytest.mark.parametrize("dtype", [F32, F64])
def test_normaliser_limits_near_unit(p32, p64, dtype):
    plant = p32 if dtype == F32 else p64
    n = plant.normaliser
    tol = 1e-15 if dtype == F64 else 1e-6
    torch.testing.assert_close(n.theta_to_unit(plant.lower), -torch.ones(6, dtype=dtype), rtol=0, atol=tol)
    torch.testing.assert_close(n.theta_to_unit(plant.upper), torch.ones(6, dtype=dtype), rtol=0, atol=tol)
    torch.testing.assert_close(n.theta_from_unit(-torch.ones(6, dtype=dtype)), plant.lower, rtol=0, atol=tol * 4)
    torch.testing.assert_close(n.theta_from_unit(torch.ones(6, dtype=dtype)), plant.upper, rtol=0, atol=tol * 4)


@pytest.mark.parametrize("dtype", [F32, F64])
def test_normaliser_limits_exactly_unit(p32, p64, dtype):
    plant = p32 if dtype == F32 else p64
    n = plant.normaliser
    assert n.theta_to_unit(plant.lower).tolist() == [-1.0] * 6
    assert n.theta_to_unit(plant.upper).tolist() == [1.0] * 6


def test_normaliser_image_corners_exactly_unit(p64):
    n = p64.normaliser
    w, h = 320.0, 240.0
    corners = torch.tensor([[0, 0, 0, 0], [w, h, w, h], [0, h, w, 0], [w / 2, h / 2, w / 2, h / 2]], dtype=F64)
    assert n.u_to_unit(corners).tolist() == [[-1.0] * 4, [1.0] * 4, [-1.0, 1.0, 1.0, -1.0], [0.0] * 4]
    assert n.u_from_unit(n.u_to_unit(corners)).tolist() == corners.tolist()
    # a pixel difference has no offset
    assert n.du_to_unit(torch.tensor([160.0, 120.0, 0.0, -120.0], dtype=F64)).tolist() == [1.0, 1.0, 0.0, -1.0]


def test_normaliser_of_other_ranges():
    n = Normaliser(torch.tensor([0.0, -2.0], dtype=F64), torch.tensor([1.0, 2.0], dtype=F64),
                   torch.tensor([640.0, 480.0, 100.0, 50.0], dtype=F64))
    assert n.theta_to_unit(torch.tensor([0.5, 0.0], dtype=F64)).tolist() == [0.0, 0.0]
    assert n.u_to_unit(torch.tensor([640.0, 0.0, 50.0, 50.0], dtype=F64)).tolist() == [1.0, -1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        n.theta_to_unit(torch.zeros(3, dtype=F64))


# ---------------------------------------------------------------------------------------------
# sensor noise
# ---------------------------------------------------------------------------------------------
def noisy_plant(dtype=F64, **plant_cfg):
    return Plant.from_config(ROBOT_CFG, camera_cfg(), plant_cfg, dtype=dtype)


def test_noise_off_by_default(p64):
    assert p64.noise.std_px == 0 and not p64.noise.round_px and not p64.noise.active
    theta = p64.sample_joints(1000, gen(17))
    assert torch.equal(p64.observe(theta, gen(1)), p64.image(theta))
    _, x, u = p64.sample_workspace(300, generator=gen(18), chunk=65536)
    assert torch.equal(u, p64.project(x))


def test_gaussian_noise_std():
    plant = noisy_plant(noise_px=0.3)
    assert plant.noise.active
    theta = plant.sample_workspace(2000, generator=gen(19), chunk=131072)[0]
    theta = theta.repeat(25, 1)  # 50,000 observations, 200,000 pixel values
    d = plant.observe(theta, gen(20)) - plant.image(theta)
    std = d.std().item()
    print(f"empirical noise std: {std:.4f} px (configured 0.3)")
    assert abs(std - 0.3) < 0.02
    assert abs(d.mean().item()) < 0.01
    for k in range(4):  # every image coordinate is perturbed alike
        assert abs(d[:, k].std().item() - 0.3) < 0.02
    # reproducible from the generator, different otherwise
    assert torch.equal(plant.observe(theta[:10], gen(21)), plant.observe(theta[:10], gen(21)))
    assert not torch.equal(plant.observe(theta[:10], gen(21)), plant.observe(theta[:10], gen(22)))
    # sampled training data carries the noise too (u observed), x stays exact
    th, x, u = plant.sample_workspace(2000, generator=gen(23), chunk=131072)
    du = u - plant.image(th)
    assert abs(du.std().item() - 0.3) < 0.03
    torch.testing.assert_close(x, plant.position(th), rtol=0, atol=1e-12)


def test_rounding_to_whole_pixels():
    plant = noisy_plant(round_px=True)
    theta = plant.sample_workspace(500, generator=gen(24), chunk=65536)[0]
    u = plant.observe(theta, gen(25))
    assert torch.equal(u, torch.round(u))
    assert (u - plant.image(theta)).abs().max().item() <= 0.5
    plant = noisy_plant(noise_px=0.3, round_px=True)
    u = plant.observe(theta, gen(26))
    assert torch.equal(u, torch.round(u))
    _, _, u = plant.sample_workspace(500, generator=gen(27), chunk=65536)
    assert torch.equal(u, torch.round(u))


@pytest.mark.parametrize("std", [-0.1, float("nan"), float("inf")])
def test_bad_noise_is_config_error(std):
    with pytest.raises(ConfigError, match="noise_px"):
        noisy_plant(noise_px=std)
    with pytest.raises(ConfigError, match="noise_px"):
        SensorNoise(std)


# ---------------------------------------------------------------------------------------------
# gradients
# ---------------------------------------------------------------------------------------------
def test_gradcheck_image_of_theta(p64):
    theta = p64.sample_workspace(4, generator=gen(28), chunk=65536)[0].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(p64.image, (theta,), eps=1e-6, atol=1e-5, rtol=1e-4)
    assert torch.autograd.gradcheck(p64.position, (theta,), eps=1e-6, atol=1e-7)


def test_gradcheck_fast_projection_of_x(p64):
    x = p64.sample_workspace(4, generator=gen(29), chunk=65536)[1].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(p64.project, (x,), eps=1e-7, atol=1e-4, rtol=1e-5)


def test_image_jacobian_matches_rig(p64):
    theta = p64.sample_workspace(3, generator=gen(30), chunk=65536)[0]
    for th in theta:
        J_fast = torch.autograd.functional.jacobian(p64.image, th)
        J_rig = torch.autograd.functional.jacobian(lambda t: p64.rig.project(p64.position(t)), th)
        torch.testing.assert_close(J_fast, J_rig, rtol=1e-8, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# generality: another URDF
# ---------------------------------------------------------------------------------------------
TINY_LO, TINY_HI = (0.1, -0.25, 0.0), (0.5, 0.25, 0.5)


def tiny_rig_cfg():
    def cam(name, y):
        return dict(name=name, eye=[1.8, y, 0.6], target=[0.3, 0.0, 0.25], f=4.0, kappa1=0.01,
                    dx=0.01, dy=0.01, width=320, height=240)
    return {"cameras": [cam("a", -0.3), cam("b", 0.3)]}


@pytest.fixture(scope="module")
def tiny():
    robot = Robot.from_urdf(TINY, end_link="tip", dtype=F64)
    return Plant(robot, StereoRig.from_config(tiny_rig_cfg(), dtype=F64), TINY_LO, TINY_HI)


def test_tiny_arm_plant(tiny):
    assert tiny.n_joints == 3
    assert tiny.lower.tolist() == [-3.0, -1.5, -2.0] and tiny.upper.tolist() == [3.0, 1.5, 2.0]
    assert tiny.rig.visible(box_corners(tiny)).all()
    theta = tiny.sample_joints(1000, gen(31))
    x = tiny.position(theta)
    torch.testing.assert_close(x, tiny.robot.chain_position(theta), rtol=0, atol=1e-12)
    # the fixture's hand-computed geometry (see its header)
    a, b, c = theta.unbind(-1)
    r = 0.3 * torch.cos(b) + 0.25 * torch.cos(b - c)
    hand = torch.stack([r * torch.cos(a), r * torch.sin(a), 0.3 - 0.3 * torch.sin(b) - 0.25 * torch.sin(b - c)], -1)
    torch.testing.assert_close(x, hand, rtol=0, atol=1e-7)  # see the xfail below for 1e-12
    u = tiny.image(theta.view(10, 100, 3))
    assert u.shape == (10, 100, 4)
    assert (u.reshape(-1, 4) - tiny.rig.project(x)).abs().max().item() < 1e-9


@pytest.mark.xfail(strict=True, reason="Robot.from_urdf parses the URDF through pytorch-kinematics "
                   "in torch's default dtype (float32): a float64 robot's link offsets are float32-rounded "
                   "(0.3 m -> 0.30000001 m), 1.6e-8 m off the hand-computed tiny-arm position")
def test_tiny_arm_float64_geometry_exact(tiny):
    theta = tiny.sample_joints(1000, gen(31))
    a, b, c = theta.unbind(-1)
    r = 0.3 * torch.cos(b) + 0.25 * torch.cos(b - c)
    hand = torch.stack([r * torch.cos(a), r * torch.sin(a), 0.3 - 0.3 * torch.sin(b) - 0.25 * torch.sin(b - c)], -1)
    torch.testing.assert_close(tiny.position(theta), hand, rtol=0, atol=1e-12)


def test_tiny_arm_sampling(tiny):
    theta, x, u = tiny.sample_workspace(700, generator=gen(32), chunk=65536)
    assert theta.shape == (700, 3) and x.shape == (700, 3) and u.shape == (700, 4)
    assert ((theta >= tiny.lower) & (theta <= tiny.upper)).all()
    assert tiny.in_box(x).all() and tiny.rig.visible(x).all()
    torch.testing.assert_close(x, tiny.position(theta), rtol=0, atol=1e-12)
    assert (u - tiny.rig.project(x)).abs().max().item() < 1e-9
    assert 0.01 < tiny.workspace_fraction(20_000, gen(33)) < 0.5
    n = tiny.normaliser
    torch.testing.assert_close(n.theta_from_unit(n.theta_to_unit(theta)), theta, rtol=0, atol=1e-12)


def test_tiny_arm_gradcheck(tiny):
    theta = tiny.sample_workspace(3, generator=gen(34), chunk=65536)[0].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(tiny.image, (theta,), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_tiny_arm_wrong_last_dim(tiny):
    with pytest.raises(ValueError, match=r"theta must have shape \[\.\.\., 3\], got \[4, 6\]"):
        tiny.position(torch.zeros(4, 6, dtype=F64))
    with pytest.raises(ValueError, match=r"\[4, 6\]"):
        tiny.image(torch.zeros(4, 6, dtype=F64))


def test_tiny_arm_from_config():
    plant = Plant.from_config({"urdf": str(TINY), "end_link": "tip"}, tiny_rig_cfg(),
                              {"box_lo": list(TINY_LO), "box_hi": list(TINY_HI)}, dtype=F64)
    assert plant.n_joints == 3
    theta, x, _ = plant.sample_workspace(50, generator=gen(35), chunk=65536)
    assert plant.valid(x).all()
    # a sub-set of learned joints: j2 held at 0
    plant = Plant.from_config({"urdf": str(TINY), "end_link": "tip", "learned_joints": ["j1", "j3"]},
                              tiny_rig_cfg(), {"box_lo": list(TINY_LO), "box_hi": list(TINY_HI)}, dtype=F64)
    assert plant.n_joints == 2 and plant.lower.tolist() == [-3.0, -2.0]
    th = plant.sample_joints(50, gen(36))
    full = torch.stack([th[:, 0], torch.zeros(50, dtype=F64), th[:, 1]], -1)
    torch.testing.assert_close(plant.position(th), plant.robot.chain_position(th), rtol=0, atol=1e-12)
    torch.testing.assert_close(plant.robot.full_angles(th), full)


# ---------------------------------------------------------------------------------------------
# bad input through the Python API
# ---------------------------------------------------------------------------------------------
def test_missing_urdf_is_robot_error(tmp_path):
    missing = tmp_path / "nope.urdf"
    with pytest.raises(RobotError, match="nope.urdf"):
        Plant.from_config({"urdf": str(missing), "end_link": "tool"}, camera_cfg(), {})


def test_malformed_urdf_is_robot_error(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text('<robot name="x"><link name="a"/><joint name=')
    with pytest.raises(RobotError, match="malformed URDF"):
        Plant.from_config({"urdf": str(bad), "end_link": "tool"}, camera_cfg(), {})


def test_unknown_end_link_is_robot_error():
    with pytest.raises(RobotError, match="'nope'"):
        Plant.from_config({"urdf": "powercube.urdf", "end_link": "nope"}, camera_cfg(), {})


@pytest.mark.parametrize("f", [0.0, -1.0])
def test_nonpositive_focal_length_is_camera_error(f):
    cfg = camera_cfg()
    cfg["cameras"][0]["f"] = f
    with pytest.raises(CameraError, match=r"f must be > 0"):
        Plant.from_config(ROBOT_CFG, cfg, {})


@pytest.mark.parametrize("key,value", [("width", 0), ("height", -240), ("dx", 0.0)])
def test_bad_sensor_is_camera_error(key, value):
    cfg = camera_cfg()
    cfg["cameras"][1][key] = value
    with pytest.raises(CameraError, match=key):
        Plant.from_config(ROBOT_CFG, cfg, {})


@pytest.mark.parametrize("lo,hi", [([0.3, 0.3, 0.0], [0.3, 0.8, 0.5]),     # lo == hi
                                   ([-0.3, 0.9, 0.0], [0.3, 0.8, 0.5]),    # lo > hi
                                   ([-0.3, 0.3], [0.3, 0.8, 0.5])])        # not 3 bounds
def test_bad_box_is_config_error(lo, hi):
    with pytest.raises(ConfigError, match="box"):
        Plant.from_config(ROBOT_CFG, camera_cfg(), {"box_lo": lo, "box_hi": hi})


def test_nan_box_is_config_error():
    with pytest.raises(ConfigError, match="box"):
        Plant.from_config(ROBOT_CFG, camera_cfg(), {"box_lo": [float("nan"), 0.3, 0.0]})


@pytest.mark.parametrize("bad", [torch.zeros(4, 5), torch.zeros(5), torch.zeros(2, 3, 7), torch.tensor(0.0)])
def test_wrong_theta_shape_is_value_error(p64, bad):
    bad = bad.to(F64)
    shape = re_shape(list(bad.shape))
    for fn in (p64.position, p64.image, p64.observe):
        with pytest.raises(ValueError, match=r"theta must have shape \[\.\.\., 6\], got " + shape):
            fn(bad)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        p64.valid(torch.zeros(4, 2, dtype=F64))


def re_shape(shape):
    return re.escape(str(shape))


def test_plant_errors_are_vmc_errors():
    # the entry point wrapper catches VmcError: every plant error must be one
    from vmc_torch.errors import VmcError
    for exc in (RobotError, CameraError, ConfigError):
        assert issubclass(exc, VmcError) and issubclass(exc, ValueError)
