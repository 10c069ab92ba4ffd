"""Tests of vmc_torch.imperfect: the "true" plant of the sim-to-real experiment differs from the
nominal model by the configured amounts, is reproducible from its generator, and equals the
nominal plant exactly when every imperfection is off. Fast: a few seconds on a 2-core CPU."""
from __future__ import annotations

import math

import pytest
import torch

from vmc_torch.camera import rotation_matrix
from vmc_torch.errors import ConfigError
from vmc_torch.imperfect import OffsetRobot, calibration_data, make_true_plant
from vmc_torch.learners import UnitPlant
from vmc_torch.plant import Plant

F64 = torch.float64
OFF = dict(link_mm=0.0, joint_offset_deg=0.0, camera_shift_mm=0.0, camera_rot_deg=0.0, noise_px=0.0,
           round_px=False)


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def nominal():
    return Plant.default(dtype=F64)


@pytest.fixture(scope="module")
def theta(nominal):
    return nominal.sample_joints(4000, gen(99))


def only(**kw):
    return {**OFF, **kw}


def test_all_off_equals_nominal_exactly(nominal, theta):
    true = make_true_plant(nominal, **OFF, generator=gen(0))
    assert torch.equal(true.position(theta), nominal.position(theta))
    assert torch.equal(true.image(theta), nominal.image(theta))
    assert torch.equal(true.observe(theta, gen(1)), nominal.image(theta))  # no noise, no rounding
    assert torch.equal(true.lower, nominal.lower) and torch.equal(true.upper, nominal.upper)
    assert true.rig.to_config() == nominal.rig.to_config()
    assert not true.noise.active
    # the same data stream as the nominal plant
    a = true.sample_workspace(50, gen(3))
    b = nominal.sample_workspace(50, gen(3))
    assert all(torch.equal(x, y) for x, y in zip(a, b))


def test_nominal_plant_is_untouched(nominal, theta):
    before = nominal.image(theta[:10]).clone()
    make_true_plant(nominal, generator=gen(0))
    assert torch.equal(nominal.image(theta[:10]), before)
    assert not nominal.noise.active


def test_link_perturbation_size(nominal, theta):
    true = make_true_plant(nominal, **only(link_mm=3.0), generator=gen(0))
    deltas = true.imperfection["link_delta_mm"]
    assert sorted(deltas) == ["d1", "d3", "d5", "d7"]
    assert all(abs(abs(v) - 3.0) < 1e-9 for v in deltas.values())
    gap = 1000 * (true.position(theta) - nominal.position(theta)).norm(dim=-1)  # mm
    # four +-3 mm offsets along the links: never more than their sum, of the order of one on average
    assert float(gap.max()) <= 12.0 + 1e-6
    assert 1.5 < float(gap.mean()) < 12.0
    # the URDF file of the true arm stays readable as long as the plant lives
    assert true.robot.urdf_path.is_file()
    assert torch.allclose(true.robot.chain_position(theta[:20]), true.position(theta[:20]), atol=1e-9)


def test_joint_offsets(nominal, theta):
    true = make_true_plant(nominal, **only(joint_offset_deg=1.0), generator=gen(0))
    assert isinstance(true.robot, OffsetRobot)
    off = true.robot.offset
    assert torch.allclose(off.abs(), torch.full_like(off, math.radians(1.0)), rtol=0, atol=1e-12)
    # the arm goes to theta + offset
    assert torch.allclose(true.position(theta), nominal.position(theta + off), rtol=0, atol=1e-12)
    gap = 1000 * (true.position(theta) - nominal.position(theta)).norm(dim=-1)
    # about 1 deg times the ~1 m lever arms of six joints
    assert 5.0 < float(gap.mean()) < 6 * 1.35 * 1000 * math.radians(1.0)
    J = true.robot.jacobian(theta[:5])
    assert torch.allclose(J, nominal.robot.jacobian(theta[:5] + off), atol=1e-12)


def test_camera_shift(nominal):
    true = make_true_plant(nominal, **only(camera_shift_mm=5.0, camera_rot_deg=0.3), generator=gen(0))
    for c_t, c_n in zip(true.rig.cameras, nominal.rig.cameras):
        c_t, c_n = c_t.to_config(), c_n.to_config()  # plain floats
        for k in ("rx", "ry", "rz"):
            assert abs(abs(c_t[k] - c_n[k]) - math.radians(0.3)) < 1e-12
        for k in ("tx", "ty", "tz"):
            assert abs(abs(c_t[k] - c_n[k]) - 0.005) < 1e-12
        for k in ("f", "kappa1", "cx", "cy", "sx"):  # intrinsics are where the nominal says
            assert c_t[k] == c_n[k]
        rot = lambda c: rotation_matrix(*(torch.tensor(c[k], dtype=F64) for k in ("rx", "ry", "rz")))
        dR = rot(c_t) @ rot(c_n).T
        ang = math.acos(max(-1.0, min(1.0, (float(torch.trace(dR)) - 1) / 2)))
        assert 0.2 < math.degrees(ang) < 0.3 * math.sqrt(3) + 0.05
    # the image of the same points moves by a few pixels
    x = nominal.sample_workspace(500, gen(1))[1]
    d = (true.project(x) - nominal.project(x)).norm(dim=-1)
    assert 1.0 < float(d.mean()) < 30.0


def test_sensor_noise_and_rounding(nominal, theta):
    true = make_true_plant(nominal, **only(noise_px=0.3, round_px=True), generator=gen(0))
    u = true.observe(theta, gen(5))
    clean = true.image(theta)
    assert torch.equal(u, torch.round(u))  # whole pixels
    e = u - clean
    assert float(e.abs().max()) < 0.5 + 6 * 0.3  # noise then rounding
    # rounding alone gives var 1/12; with 0.3 px noise on top the error's std is larger
    assert math.sqrt(1 / 12) < float(e.std()) < math.sqrt(1 / 12 + 0.09) + 0.03
    assert not torch.equal(true.observe(theta, gen(6)), u)
    # noise without rounding
    t2 = make_true_plant(nominal, **only(noise_px=0.3), generator=gen(0))
    e2 = t2.observe(theta, gen(5)) - t2.image(theta)
    assert abs(float(e2.std()) - 0.3) < 0.02 and not torch.equal(e2, torch.round(e2))


def test_reproducible_from_generator(nominal, theta):
    a = make_true_plant(nominal, generator=gen(7))
    b = make_true_plant(nominal, generator=gen(7))
    c = make_true_plant(nominal, generator=gen(8))
    assert a.imperfection == b.imperfection
    assert torch.equal(a.image(theta), b.image(theta))
    assert torch.equal(a.observe(theta, gen(1)), b.observe(theta, gen(1)))
    assert a.imperfection != c.imperfection
    assert not torch.equal(a.image(theta), c.image(theta))


def test_unit_plant_and_calibration_data(nominal):
    true = make_true_plant(nominal, generator=gen(0))
    up = UnitPlant(true, generator=gen(2))
    th = true.sample_workspace(10, gen(3))[0]
    v, x = up.observe(true.normaliser.theta_to_unit(th))
    assert torch.allclose(x, true.position(th))
    px = true.normaliser.u_from_unit(v)
    assert torch.allclose(px, px.round(), rtol=0, atol=1e-9)  # the cameras report whole pixels
    xw, uv = calibration_data(true, nominal, 40, gen(4))
    assert xw.shape == (40, 3) and uv.shape == (2, 40, 2)
    assert torch.equal(uv, torch.round(uv))
    xw_t, _ = calibration_data(true, nominal, 40, gen(4), world="true")
    gap = 1000 * (xw - xw_t).norm(dim=-1)  # model FK vs where the LED really is
    assert float(gap.mean()) > 3.0


def test_bad_magnitudes(nominal):
    with pytest.raises(ConfigError):
        make_true_plant(nominal, link_mm=-1.0)
    with pytest.raises(ConfigError):
        make_true_plant(nominal, camera_rot_deg=float("nan"))
