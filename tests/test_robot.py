"""Tests for vmc_torch.robot and vmc_torch.dh (the URDF writer) (fast: a few seconds on a CPU)."""
import math
from pathlib import Path

import pytest
import torch

from vmc_torch.errors import RobotError
from vmc_torch.robot import Robot

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "urdf" / "powercube.urdf"
TINY = ROOT / "tests" / "data" / "tiny_arm.urdf"
D1, D3, D5, D7 = 0.390, 0.370, 0.310, 0.2656
TABLE_II_DEG = [(-160, 160), (-95, 95), (-160, 160), (-50, 120), (-90, 90), (-120, 120)]


@pytest.fixture(scope="module")
def robot64():
    return Robot.from_urdf(URDF, dtype=torch.float64)


def _random_theta(robot, n, seed=0):
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.n_learned, generator=g, dtype=torch.float64)
    return robot.lower + (robot.upper - robot.lower) * u


def eq1(theta):
    """The paper's Eq. (1), written out: theta [..., 6] rad -> [..., 3] m."""
    c = [None] + list(torch.cos(theta).unbind(-1))
    s = [None] + list(torch.sin(theta).unbind(-1))
    a = c[4] * c[5] * D7 * s[6] + (c[6] * D7 + D5) * s[4]
    inner = c[2] * (c[3] * a - D7 * s[3] * s[5] * s[6]) \
        + s[2] * (-c[5] * D7 * s[4] * s[6] + c[4] * (c[6] * D7 + D5) + D3)
    side = s[3] * a + c[3] * D7 * s[5] * s[6]
    x = c[1] * inner - s[1] * side
    y = s[1] * inner + c[1] * side
    z = -s[2] * (c[3] * a - D7 * s[3] * s[5] * s[6]) \
        + c[2] * (-c[5] * D7 * s[4] * s[6] + c[4] * (c[6] * D7 + D5) + D3) + D1
    return torch.stack([x, y, z], dim=-1)


def test_urdf_is_regenerated_byte_for_byte():
    from vmc_torch import dh as mod
    assert mod.make_urdf(mod.DH_TABLE, mod.LIMITS_DEG).encode("utf-8") == URDF.read_bytes()


def test_fused_matches_chain_fk(robot64):
    th = _random_theta(robot64, 4000)
    err = (robot64.position(th) - robot64.chain_position(th)).abs().max().item()
    assert err <= 1e-7


def test_fused_matches_paper_eq1(robot64):
    th = _random_theta(robot64, 4000, seed=1)
    err = (robot64.position(th) - eq1(th)).abs().max().item()
    assert err <= 1e-7
    # zero pose: arm straight up, z = d1 + d3 + d5 + d7
    p0 = robot64.position(torch.zeros(6, dtype=torch.float64))
    assert torch.allclose(p0, torch.tensor([0.0, 0.0, D1 + D3 + D5 + D7], dtype=torch.float64),
                          atol=1e-7)


def test_jacobian_matches_finite_differences(robot64):
    th = _random_theta(robot64, 64, seed=2)
    J = robot64.jacobian(th)
    assert J.shape == (64, 3, 6)
    h = 1e-6
    cols = []
    for i in range(6):
        e = torch.zeros(6, dtype=torch.float64)
        e[i] = h
        cols.append((robot64.position(th + e) - robot64.position(th - e)) / (2 * h))
    J_fd = torch.stack(cols, dim=-1)
    rel = (J - J_fd).abs().max() / J_fd.abs().max()
    assert rel.item() <= 1e-6
    assert (J - torch.func.vmap(torch.func.jacrev(robot64.position))(th)).abs().max() <= 1e-12


def test_limits_and_learned_joints(robot64):
    assert robot64.learned_names == [f"joint{i}" for i in range(1, 7)]
    assert robot64.joint_names == [f"joint{i}" for i in range(1, 8)]
    assert robot64.held == {"joint7": 0.0}
    lo = torch.tensor([math.radians(a) for a, _ in TABLE_II_DEG], dtype=torch.float64)
    hi = torch.tensor([math.radians(b) for _, b in TABLE_II_DEG], dtype=torch.float64)
    assert torch.equal(robot64.lower, lo) and torch.equal(robot64.upper, hi)
    assert "joint7: [-360, 360] deg, held at 0" in robot64.describe()


def test_full_angles_and_held_joint():
    r = Robot.from_urdf(URDF, learned_joints=[f"joint{i}" for i in range(1, 8) if i != 3],
                        held={"joint3": 0.4}, dtype=torch.float64)
    th = _random_theta(r, 100, seed=3)
    full = r.full_angles(th)
    assert torch.equal(full[:, 2], torch.full((100,), 0.4, dtype=torch.float64))
    assert torch.equal(full[:, [0, 1, 3, 4, 5, 6]], th)
    assert (r.position(th) - r.chain_position(th)).abs().max() <= 1e-7
    ref = eq1(full[:, :6])  # position does not depend on joint 7
    assert (r.position(th) - ref).abs().max() <= 1e-7


def test_batch_shapes_and_dtypes(robot64):
    r32 = Robot.from_urdf(URDF)  # float32
    th = _random_theta(robot64, 6, seed=4).reshape(2, 3, 6)
    p32 = r32.position(th.float())
    assert p32.shape == (2, 3, 3) and p32.dtype == torch.float32
    assert (p32.double() - eq1(th)).abs().max() <= 1e-5
    assert r32.jacobian(th.float()).shape == (2, 3, 3, 6)
    assert r32.chain_position(th.float()).shape == (2, 3, 3)
    # a float32 robot given float64 angles computes in float64
    p64 = r32.position(th)
    assert p64.dtype == torch.float64 and (p64 - eq1(th)).abs().max() <= 1e-7
    assert robot64.position(th[0, 0]).shape == (3,)
    r_moved = r32.to(dtype=torch.float64)
    assert r_moved is not r32 and r_moved.lower.dtype == torch.float64
    assert r32.chain.dtype == torch.float32  # the original is untouched
    assert (r_moved.chain_position(th) - eq1(th)).abs().max() <= 1e-7
    assert r32.to() is r32


def test_bad_inputs(tmp_path, robot64):
    with pytest.raises(RobotError, match="nope.urdf"):
        Robot.from_urdf(tmp_path / "nope.urdf")
    bad = tmp_path / "bad.urdf"
    bad.write_bytes(b"<robot name='x'><link name='a'>")
    with pytest.raises(RobotError, match="malformed URDF .*bad.urdf"):
        Robot.from_urdf(bad)
    with pytest.raises(RobotError, match=r"unknown end link 'toolx' .*links: base, link1, .*tool"):
        Robot.from_urdf(URDF, end_link="toolx")
    with pytest.raises(RobotError, match="unknown learned joint 'joint9'"):
        Robot.from_urdf(URDF, learned_joints=["joint1", "joint9"])
    with pytest.raises(RobotError, match="no movable joints"):
        Robot.from_urdf(URDF, end_link="base")
    nolimit = tmp_path / "nolimit.urdf"
    nolimit.write_bytes(TINY.read_bytes().replace(b'<limit lower="-1.5" upper="1.5" effort="1" velocity="1"/>', b""))
    with pytest.raises(RobotError, match="'j2'"):
        Robot.from_urdf(nolimit, end_link="tip")
    with pytest.raises(ValueError, match=r"theta must have shape \[\.\.\., 6\], got \[4, 5\]"):
        robot64.position(torch.zeros(4, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"\[4, 5\]"):
        robot64.jacobian(torch.zeros(4, 5, dtype=torch.float64))
    for e in (RobotError,):
        try:
            Robot.from_urdf(URDF, end_link="toolx")
        except e as err:
            assert "\n" not in str(err)


def tiny_closed_form(th):
    a, b, c = th.unbind(-1)
    r = 0.3 * torch.cos(b) + 0.25 * torch.cos(b - c)
    z = 0.3 - 0.3 * torch.sin(b) - 0.25 * torch.sin(b - c)
    return torch.stack([r * torch.cos(a), r * torch.sin(a), z], dim=-1)


def test_tiny_arm():
    r = Robot.from_urdf(TINY, end_link="tip", dtype=torch.float64)
    assert r.learned_names == ["j1", "j2", "j3"] and r.n_learned == 3
    assert torch.equal(r.upper, torch.tensor([3.0, 1.5, 2.0], dtype=torch.float64))
    th = _random_theta(r, 2000, seed=5)
    assert (r.position(th) - r.chain_position(th)).abs().max() <= 1e-7
    assert (r.position(th) - tiny_closed_form(th)).abs().max() <= 1e-7
    # by hand: j1 = 90 deg, j2 = 0, j3 = 90 deg (about -y: tip link points up)
    p = r.position(torch.tensor([math.pi / 2, 0.0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(p, torch.tensor([0.0, 0.3, 0.55], dtype=torch.float64), atol=1e-7)
    J = r.jacobian(th[:32])
    J_ad = torch.func.vmap(torch.func.jacrev(r.position))(th[:32])
    assert (J - J_ad).abs().max() <= 1e-12


def test_prismatic_and_tilted_axis(tmp_path):
    # tiny arm with j2 made prismatic along a tilted axis: fused FK and Jacobian vs the chain
    text = TINY.read_bytes().replace(b'<joint name="j2" type="revolute">', b'<joint name="j2" type="prismatic">')
    text = text.replace(b'<axis xyz="0 1 0"/>', b'<axis xyz="0.3 0.5 0.8"/>')
    path = tmp_path / "pris.urdf"
    path.write_bytes(text)
    r = Robot.from_urdf(path, end_link="tip", dtype=torch.float64)
    th = _random_theta(r, 500, seed=6)
    assert (r.position(th) - r.chain_position(th)).abs().max() <= 1e-7
    J_chain = r.chain.jacobian(r.full_angles(th[:16]))[:, :3, :]  # pk's geometric Jacobian
    assert (r.jacobian(th[:16]) - J_chain).abs().max() <= 1e-7
    J_ad = torch.func.vmap(torch.func.jacrev(r.position))(th[:16])
    assert (r.jacobian(th[:16]) - J_ad).abs().max() <= 1e-12
    # compiled, any batch (here 3 and 500 configurations) takes the joint-by-joint pass
    # (linalg.written_out): the same FK
    for batch in (th[:3], th):
        torch._dynamo.reset()
        compiled = torch.compile(r.position, fullgraph=True, backend="aot_eager")(batch)
        assert (compiled - r.position(batch)).abs().max() <= 1e-15


def test_unknown_urdf_tags_are_one_warning(tmp_path, caplog, capfd):
    # a URDF with simulator-only tags the parser does not model: one logged line naming them, no stderr
    text = TINY.read_bytes().replace(b'<link name="link1"/>',
                                     b'<link name="link1"><contact><lateral_friction value="1"/></contact><sensor_mount/></link>')
    text = text.replace(b'<link name="link2"/>', b'<link name="link2"><contact/></link>')
    path = tmp_path / "tags.urdf"
    path.write_bytes(text)
    with caplog.at_level("WARNING", logger="vmc_torch.robot"):
        r = Robot.from_urdf(path, end_link="tip", dtype=torch.float64)
    assert r.n_learned == 3
    assert capfd.readouterr().err == ""
    lines = [rec.getMessage() for rec in caplog.records if rec.name == "vmc_torch.robot"]
    assert len(lines) == 1 and "3 elements" in lines[0] and "contact x2" in lines[0] and "sensor_mount" in lines[0], lines
