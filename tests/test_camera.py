"""Tests of the differentiable Tsai camera and the stereo rig (vmc_torch/camera.py)."""

import itertools
import math
from pathlib import Path

import pytest
import torch

from vmc_torch.camera import (DEFAULT_CONFIG, PARAM_NAMES, StereoRig, TsaiCamera,
                              euler_from_rotation, rotation_matrix)
from vmc_torch.errors import CameraError

F64 = torch.float64
BOX_LO, BOX_HI = (-0.3, 0.3, 0.0), (0.3, 0.8, 0.5)
CENTRE = (0.0, 0.55, 0.25)
INTR = dict(f=4.0, dx=0.01, dy=0.01, width=320, height=240)


def box_corners(dtype=F64):
    return torch.tensor(list(itertools.product(*zip(BOX_LO, BOX_HI))), dtype=dtype)


def oblique_camera(kappa1=0.05, dtype=F64):
    """A camera with all angles non-zero, off-centre principal point, sx != 1."""
    return TsaiCamera(rx=0.3, ry=-0.2, rz=0.4, tx=0.05, ty=-0.1, tz=1.5, f=4.0, kappa1=kappa1,
                      cx=158.0, cy=123.0, sx=1.05, dx=0.01, dy=0.012, width=320, height=240,
                      name="oblique", dtype=dtype)


def points_in_front(cam, n=6, seed=0):
    """World points whose camera-frame z is in [1, 2] m and that fall near/inside the image."""
    g = torch.Generator().manual_seed(seed)
    x_c = torch.empty(n, 3, dtype=F64)
    x_c[:, 2] = 1 + torch.rand(n, generator=g, dtype=F64)
    x_c[:, :2] = (torch.rand(n, 2, generator=g, dtype=F64) - 0.5) * 0.7 * x_c[:, 2:3]
    x_c[0, :2] = 0.0  # on the optical axis: r_u = 0
    with torch.no_grad():
        R, T = cam.rotation(), cam.translation()
        return (x_c - T) @ R  # x_w = R^T (x_c - T)


@pytest.fixture(scope="module")
def rig():
    return StereoRig.default(dtype=F64)


# ---------------------------------------------------------------------------------------------
def test_hand_worked_pixel():
    # identity rotation, T = (0, 0, 1): x_c = (0.1, -0.05, 2.0) m -> x_u = 4*0.05 = 0.2 mm,
    # y_u = -0.1 mm -> x_f = 1.2*0.2/0.01 + 150 = 174, y_f = -0.1/0.01 + 120 = 110.
    cam = TsaiCamera(rx=0, ry=0, rz=0, tx=0, ty=0, tz=1.0, f=4.0, kappa1=0.0, cx=150, cy=120,
                     sx=1.2, dx=0.01, dy=0.01, width=320, height=240, dtype=F64)
    uv = cam.project(torch.tensor([0.1, -0.05, 1.0], dtype=F64))
    assert uv.tolist() == pytest.approx([174.0, 110.0], abs=1e-12)


def test_hand_worked_distortion():
    # kappa1 = 2.5: x_d = 0.2 mm, y_d = 0 gives x_u = 0.2 (1 + 2.5*0.04) = 0.22 mm, i.e.
    # x_c / z_c = 0.22 / 4 = 0.055 -> x_f = 0.2 / 0.01 + 160 = 180 (undistorted would be 182).
    cam = TsaiCamera(rx=0, ry=0, rz=0, tx=0, ty=0, tz=0, f=4.0, kappa1=2.5, cx=160, cy=120,
                     dx=0.01, dy=0.01, width=320, height=240, dtype=F64)
    uv = cam.project(torch.tensor([0.11, 0.0, 2.0], dtype=F64))
    assert uv.tolist() == pytest.approx([180.0, 120.0], abs=1e-10)


def test_distortion_inversion_exact():
    cam = oblique_camera(kappa1=0.05)
    x = points_in_front(cam, n=50)
    x_c = cam.world_to_camera(x)
    xy_u = cam.f * x_c[:, :2] / x_c[:, 2:3]
    xy_d = cam.pixel_to_sensor(cam.project(x))
    # Tsai's forward model, written out here independently of cam.undistort
    r2 = (xy_d ** 2).sum(-1, keepdim=True)
    recomputed = xy_d * (1 + cam.kappa1 * r2)
    assert (recomputed - xy_u).abs().max().item() < 1e-10
    assert (cam.undistort(cam.distort(xy_u)) - xy_u).abs().max().item() < 1e-10
    # barrel distortion: distorted points sit strictly closer to the centre (except on axis)
    assert (r2.squeeze(-1)[1:] < (xy_u[1:] ** 2).sum(-1)).all()


def test_gradcheck_points():
    cam = oblique_camera()
    x = points_in_front(cam, n=5).requires_grad_(True)
    assert torch.autograd.gradcheck(cam.project, (x,))


def test_gradcheck_all_parameters():
    cam = oblique_camera()
    x = points_in_front(cam, n=5)
    names = PARAM_NAMES
    assert len(names) == 11
    params = tuple(getattr(cam, k).detach().clone().requires_grad_(True) for k in names)

    def f(*ps):  # cam(x) is cam.project(x), with the 11 parameters swapped in
        return torch.func.functional_call(cam, dict(zip(names, ps)), (x,))

    assert torch.autograd.gradcheck(f, params)
    # and every parameter actually influences the projection
    out = f(*params).sum()
    grads = torch.autograd.grad(out, params)
    assert all(g.abs().item() > 0 for g in grads)


def test_rotation_convention():
    a, b, g = 0.3, -0.7, 1.1
    R = rotation_matrix(torch.tensor(a, dtype=F64), torch.tensor(b, dtype=F64),
                        torch.tensor(g, dtype=F64))

    def Rx(t):
        return torch.tensor([[1, 0, 0], [0, math.cos(t), -math.sin(t)],
                             [0, math.sin(t), math.cos(t)]], dtype=F64)

    def Ry(t):
        return torch.tensor([[math.cos(t), 0, math.sin(t)], [0, 1, 0],
                             [-math.sin(t), 0, math.cos(t)]], dtype=F64)

    def Rz(t):
        return torch.tensor([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0],
                             [0, 0, 1]], dtype=F64)

    assert torch.allclose(R, Rz(g) @ Ry(b) @ Rx(a), atol=1e-14)
    assert R[2, 0].item() == pytest.approx(-math.sin(b))
    assert euler_from_rotation(R) == pytest.approx((a, b, g), abs=1e-12)
    # gimbal lock (ry = pi/2): the extracted angles still rebuild R
    R2 = rotation_matrix(*(torch.tensor(v, dtype=F64) for v in (0.4, math.pi / 2, 0.0)))
    e = euler_from_rotation(R2)
    R3 = rotation_matrix(*(torch.tensor(v, dtype=F64) for v in e))
    assert torch.allclose(R2, R3, atol=1e-12)


@pytest.mark.parametrize("eye", [(-0.5, 1.9, 0.5), (1.7, 0.55, 0.9), (0.2, -1.5, 0.4),
                                 (0.0, 0.6, 2.0)])
def test_look_at(eye):
    target = CENTRE
    cam = TsaiCamera.look_at(eye, target, kappa1=0.01, dtype=F64, **INTR)
    with torch.no_grad():
        uv = cam.project(torch.tensor(target, dtype=F64))
        assert uv.tolist() == pytest.approx([160.0, 120.0], abs=1e-9)
        R = cam.rotation()
        assert torch.allclose(R @ R.T, torch.eye(3, dtype=F64), atol=1e-12)
        assert torch.linalg.det(R).item() == pytest.approx(1.0, abs=1e-12)
        # optical axis (third row of R) points from eye to target
        d = torch.tensor(target, dtype=F64) - torch.tensor(eye, dtype=F64)
        assert torch.allclose(R[2], d / d.norm(), atol=1e-12)
        # image y points down relative to up, image x is horizontal: a point moved 5 cm up
        # (perpendicular to the axis) lands straight above the centre in the image
        up = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
        assert (R[1] @ up).item() < 0 and (R[0] @ up).item() == pytest.approx(0.0, abs=1e-12)
        lift = up - (up @ R[2]) * R[2]
        uv_up = cam.project(torch.tensor(target, dtype=F64) + 0.05 * lift / lift.norm())
        assert uv_up[0].item() == pytest.approx(160.0, abs=1e-9)
        assert uv_up[1].item() < 120.0 - 5.0
        assert torch.allclose(cam.position(), torch.tensor(eye, dtype=F64), atol=1e-12)
        # round trip R -> (rx, ry, rz) -> R
        e = euler_from_rotation(R)
        R2 = rotation_matrix(*(torch.tensor(v, dtype=F64) for v in e))
        assert torch.allclose(R, R2, atol=1e-12)
        assert e == pytest.approx((cam.rx.item(), cam.ry.item(), cam.rz.item()), abs=1e-12)


def test_config_round_trip(rig):
    x = torch.rand(7, 3, dtype=F64) * 0.6 + torch.tensor([-0.3, 0.3, 0.0], dtype=F64)
    cfg = rig.to_config()
    assert set(cfg["cameras"][0]) == {"name", *PARAM_NAMES, "dx", "dy", "width", "height"}
    rig2 = StereoRig.from_config(cfg, dtype=F64)
    with torch.no_grad():
        assert torch.equal(rig.project(x), rig2.project(x))
        assert torch.equal(rig.image_size, rig2.image_size)
    assert [c.name for c in rig2.cameras] == ["left", "right"]
    # an oblique explicit camera survives the round trip too
    cam = oblique_camera()
    cam2 = TsaiCamera.from_config(cam.to_config(), dtype=F64)
    with torch.no_grad():
        assert torch.equal(cam.project(x), cam2.project(x))


def test_default_rig(rig):
    corners = box_corners()
    with torch.no_grad():
        assert rig.visible(corners).all()
        u = rig.project(corners)
        size = rig.image_size
        margin = torch.minimum(u, size - u).min().item()
    assert margin >= 8.0
    assert size.tolist() == [320.0, 240.0, 320.0, 240.0]
    mm = rig.mm_per_px(CENTRE)
    assert 2.7 <= mm <= 3.5
    eyes = [c.position().detach() for c in rig.cameras]
    baseline = (eyes[0] - eyes[1]).norm().item()
    assert 0.5 <= baseline <= 1.5
    assert all(e[1].item() > 0.8 or abs(e[0].item()) > 0.3 for e in eyes)
    for c in rig.cameras:
        assert c.kappa1.item() != 0.0
        assert (c.width, c.height) == (320, 240)
    # a point straight behind camera 1 projects onto its image centre but is not visible
    cam = rig.cameras[0]
    with torch.no_grad():
        axis = cam.rotation()[2]
        behind = cam.position() - 0.5 * axis
        assert cam.project(behind).tolist() == pytest.approx([160.0, 120.0], abs=1e-9)
        assert not cam.visible(behind).item()
        assert not rig.visible(behind).item()
        # a point far off to the side, in front of both cameras but outside the images
        assert not rig.visible(torch.tensor([3.0, 0.55, 0.25], dtype=F64)).item()
    assert "left" in rig.describe() and "320x240" in rig.describe()


def test_mm_per_px_matches_finite_differences(rig):
    x0 = torch.tensor(CENTRE, dtype=F64)
    h = 1e-6
    with torch.no_grad():
        J = torch.stack([(rig.project(x0 + h * e) - rig.project(x0 - h * e)) / (2 * h)
                         for e in torch.eye(3, dtype=F64)], -1)  # [4, 3] px per m
    assert torch.allclose(rig.image_jacobian(x0), J, rtol=1e-6, atol=1e-3)
    expected = 1000.0 * math.sqrt(3.0 / (J ** 2).sum().item())
    assert rig.mm_per_px(x0) == pytest.approx(expected, rel=1e-6)
    # the rms ratio it stands for, estimated by sampling isotropic small displacements
    g = torch.Generator().manual_seed(1)
    dx = torch.randn(20000, 3, generator=g, dtype=F64)
    ratio = dx.norm(dim=-1).pow(2).mean().sqrt() / (dx @ J.T).norm(dim=-1).pow(2).mean().sqrt()
    assert 1000.0 * ratio.item() == pytest.approx(expected, rel=0.02)


def test_batch_shapes_and_float32(rig):
    x = box_corners().reshape(2, 4, 3)
    with torch.no_grad():
        u64 = rig.project(x)
        assert u64.shape == (2, 4, 4)
        assert torch.equal(u64.reshape(8, 4), rig.project(x.reshape(8, 3)))
        assert rig.visible(x).shape == (2, 4)
        assert rig.project(x[0, 0]).shape == (4,)
        rig32 = StereoRig.default(dtype=torch.float32)
        assert rig32.cameras[0].f.dtype == torch.float32
        assert rig32.image_size.dtype == torch.float32
        u32 = rig32.project(x.float())
        assert u32.dtype == torch.float32
        assert (u32.double() - u64).abs().max().item() < 1e-3
        assert rig32.visible(x.float()).all()
        # .to() moves the parameters and buffers
        rig64 = rig32.to(F64)
        assert rig64.cameras[1].kappa1.dtype == F64 and rig64.cameras[1].dx.dtype == F64
        assert rig64.image_size.dtype == F64


def _entry(**kw):
    d = dict(name="cam", eye=[0.0, 2.0, 0.5], target=list(CENTRE), f=4.0, kappa1=0.01,
             dx=0.01, dy=0.01, width=320, height=240)
    d.update(kw)
    return {k: v for k, v in d.items() if v is not None}


@pytest.mark.parametrize("kw, words", [
    (dict(f=-4.0), ["'cam'", "f must be > 0", "-4.0"]),
    (dict(f=0.0), ["f must be > 0"]),
    (dict(width=0), ["width", "0"]),
    (dict(height=240.5), ["height", "240.5"]),
    (dict(dx=-0.01), ["dx must be > 0"]),
    (dict(sx=0.0), ["sx must be > 0"]),
    (dict(kappa1=float("nan")), ["kappa1 must be finite"]),
    (dict(focal=4.0), ["unknown key 'focal'"]),
    (dict(rx=0.1), ["unknown key 'rx'"]),  # explicit key in a look-at entry
    (dict(f=None), ["missing key 'f'"]),
    (dict(eye=list(CENTRE)), ["eye must differ from target"]),
    (dict(eye=[0.0, 0.55, 2.0], up=[0, 0, 1]), ["up", "parallel"]),
    (dict(eye=[0.0, 2.0]), ["eye must be a list of 3"]),
    (dict(f="4mm"), ["f must be a number"]),
])
def test_bad_camera_entry(kw, words):
    with pytest.raises(CameraError) as e:
        TsaiCamera.from_config(_entry(**kw))
    msg = str(e.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_bad_constructor_and_rig():
    good = oblique_camera().to_config()
    with pytest.raises(CameraError, match=r"camera 'oblique': f must be > 0 mm, got -4.0"):
        TsaiCamera(**{**good, "f": -4.0})
    with pytest.raises(CameraError, match="width"):
        TsaiCamera(**{**good, "width": 0})
    with pytest.raises(CameraError, match="unknown key 'fx'"):
        TsaiCamera.from_config({**good, "fx": 400.0})
    with pytest.raises(CameraError, match="exactly 2 cameras, got 3"):
        StereoRig([oblique_camera()] * 3)
    with pytest.raises(CameraError, match="exactly 2 cameras, got 1"):
        StereoRig.from_config({"cameras": [good]})
    with pytest.raises(CameraError, match="unknown key 'camera'"):
        StereoRig.from_config({"camera": [good, good]})


def test_wrong_last_dim(rig):
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\], got \[5, 2\]"):
        rig.project(torch.zeros(5, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"got \[4\]"):
        rig.visible(torch.zeros(4, dtype=F64))
    with pytest.raises(ValueError, match=r"shape \[3\]"):
        rig.mm_per_px(torch.zeros(2, 3, dtype=F64))


def test_hydra_loads_default_group():
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    conf_dir = str(Path(DEFAULT_CONFIG).parent.parent)
    with initialize_config_dir(config_dir=conf_dir, version_base=None):
        cfg = compose(overrides=["+camera=default"])
    rig = StereoRig.from_config(cfg.camera, dtype=F64)
    ref = StereoRig.default(dtype=F64)
    x = box_corners()
    with torch.no_grad():
        assert torch.equal(rig.project(x), ref.project(x))
    assert OmegaConf.select(cfg, "camera.cameras.0.name") == "left"


def test_visible_image_edges():
    # identity pose, kappa1 = 0: pixel (u, v) at depth z is
    # x_c = ((u-cx) dx/(sx f) z, (v-cy) dy/f z, z)
    cam = TsaiCamera(rx=0, ry=0, rz=0, tx=0, ty=0, tz=0, f=4.0, kappa1=0.0, cx=160, cy=120,
                     dx=0.01, dy=0.01, width=320, height=240, dtype=F64)
    uv = torch.tensor([[-0.5, 120], [320.5, 120], [160, -0.5], [160, 240.5],      # outside
                       [0.5, 120], [319.5, 120], [160, 0.5], [160, 239.5]],      # inside
                      dtype=F64)
    z = torch.full((8, 1), 1.5, dtype=F64)
    x = torch.cat([(uv - torch.tensor([160.0, 120.0], dtype=F64)) * 0.01 / 4.0 * z, z], -1)
    assert torch.allclose(cam.project(x), uv, atol=1e-9)
    assert cam.visible(x).tolist() == [False] * 4 + [True] * 4
    assert not cam.visible(x * torch.tensor([1.0, 1.0, -1.0], dtype=F64)).any()  # behind
