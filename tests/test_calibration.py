"""Tsai calibration (vmc_torch.calibration) and its CLI (python -m vmc_torch.calibrate).

Synthetic data only: cameras from the default rig (conf/camera/default.yaml), points drawn in
front of them with a seeded generator, or the LED positions of `make_calibration_data`."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest
import torch
import yaml

from vmc_torch.calibration import (calibrate, check_points, make_calibration_data,
                                   parameter_errors, read_points_csv, refine, reprojection_error,
                                   tsai_linear, write_points_csv)
from vmc_torch.camera import PARAM_NAMES, StereoRig, TsaiCamera
from vmc_torch.errors import DataError
from vmc_torch.plant import Plant, SensorNoise

F64 = torch.float64
ANGLES = ("rx", "ry", "rz")
SENSOR = dict(width=320, height=240, dx=0.01, dy=0.01)


@pytest.fixture(scope="module")
def rig():
    return StereoRig.default(dtype=F64)


@pytest.fixture(scope="module")
def plant():
    return Plant.default(dtype=F64)


def offset_camera(cam: TsaiCamera) -> TsaiCamera:
    """The default-rig camera with a real lens's imperfections: the principal point off the
    image centre and sx != 1 (the linear stage cannot get these; refine must)."""
    cfg = cam.to_config()
    cfg.update(cx=163.7, cy=116.2, sx=1.013, kappa1=0.012)
    return TsaiCamera.from_config(cfg, dtype=F64)


def points_in_view(cam: TsaiCamera, n: int, seed: int) -> torch.Tensor:
    """n random world points (m) in front of `cam` and inside its image, around the workspace."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([-0.6, 0.0, -0.3], dtype=F64)
    span = torch.tensor([1.2, 1.2, 1.1], dtype=F64)
    kept = []
    while sum(k.shape[0] for k in kept) < n:
        x = lo + span * torch.rand(4096, 3, generator=g, dtype=F64)
        kept.append(x[cam.visible(x)])
    return torch.cat(kept)[:n]


def project(cam, x):
    with torch.no_grad():
        return cam.project(x)


def assert_params_close(est: TsaiCamera, true: TsaiCamera, rel=1e-6, ang=1e-9):
    e, t = est.to_config(), true.to_config()
    for k in PARAM_NAMES:
        if k in ANGLES:
            assert abs(e[k] - t[k]) <= ang, (k, e[k], t[k])
        else:
            assert abs(e[k] - t[k]) <= rel * abs(t[k]), (k, e[k], t[k])


# ---------------------------------------------------------------------------------------------
# noise-free recovery
# ---------------------------------------------------------------------------------------------
def test_linear_stage_exact_when_centre_known(rig):
    """Default-rig camera (principal point at the image centre): stage 1 is exact under radial
    distortion, so the linear method alone recovers every parameter (to ~1e-13)."""
    cam = rig.cameras[0]
    xw = points_in_view(cam, 200, seed=1)
    lin = tsai_linear(xw, project(cam, xw), **SENSOR)
    est = TsaiCamera(**lin, dx=0.01, dy=0.01, width=320, height=240, dtype=F64)
    assert_params_close(est, cam, rel=1e-9, ang=1e-10)


def test_noise_free_recovery_after_refine(rig):
    """Principal point off centre, sx != 1: the linear stage is close (its image centre is
    off by ~4 px), refine recovers all 11 parameters to 1e-6 relative, angles to 1e-9 rad."""
    for k, base in enumerate(rig.cameras):
        cam = offset_camera(base)
        xw = points_in_view(cam, 200, seed=10 + k)
        uv = project(cam, xw)
        est, report = calibrate(xw, uv, **SENSOR, name=base.name)
        assert_params_close(est, cam)
        assert report["train_px"]["max"] < 1e-8
        assert est.name == base.name and est.rx.dtype == F64
        # the linear stage alone: about 0.2 px mean, < 1 px max; parameters within a few percent
        lin = report["linear"]
        assert report["linear_px"]["mean"] < 0.5 and report["linear_px"]["max"] < 1.5
        assert abs(lin["f"] - 4.0) / 4.0 < 0.01
        assert abs(lin["kappa1"] - 0.012) < 1e-3
        cam_lin = TsaiCamera(**lin, dx=0.01, dy=0.01, width=320, height=240, dtype=F64)
        assert parameter_errors(cam_lin, cam)["rotation_rad"] < 0.03
        assert parameter_errors(cam_lin, cam)["eye_mm"] < 20


def test_refine_leaves_input_untouched_and_reports(rig):
    cam = offset_camera(rig.cameras[1])
    xw = points_in_view(cam, 60, seed=3)
    uv = project(cam, xw)
    cfg = cam.to_config()
    cfg.update(cx=160.0, cy=120.0, f=3.9)
    start = TsaiCamera.from_config(cfg, dtype=F64)
    out, info = refine(start, xw, uv, iters=50, return_info=True)
    assert start.to_config()["cx"] == 160.0  # a new camera, the input unchanged
    assert info["cost_final"] < 1e-12 * info["cost_initial"]
    assert info["reason"] in ("converged", "exact_fit", "no_decrease")
    assert_params_close(out, cam)


# ---------------------------------------------------------------------------------------------
# noisy LED data from the plant
# ---------------------------------------------------------------------------------------------
def test_make_calibration_data(plant):
    g = torch.Generator().manual_seed(5)
    xw, uv = make_calibration_data(plant, 50, g, noise=SensorNoise(0.0, False))
    assert xw.shape == (50, 3) and uv.shape == (2, 50, 2) and xw.dtype == F64
    assert bool(plant.rig.visible(xw).all())
    for k, cam in enumerate(plant.rig.cameras):
        torch.testing.assert_close(uv[k], project(cam, xw))
    g1, g2 = (torch.Generator().manual_seed(7) for _ in range(2))
    a = make_calibration_data(plant, 20, g1, noise=SensorNoise(0.3, True))
    b = make_calibration_data(plant, 20, g2, noise=SensorNoise(0.3, True))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert torch.equal(a[1], a[1].round())
    with pytest.raises(DataError, match="n >= 1"):
        make_calibration_data(plant, 0, g1)


def test_noisy_calibration_reaches_noise_floor(plant):
    """0.3 px Gaussian noise + whole-pixel rounding, N = 300: the fit is no worse on its own
    data than the true camera (the noise floor), and predicts held-out points well."""
    g = torch.Generator().manual_seed(11)
    noise = SensorNoise(0.3, True)
    xw, uv = make_calibration_data(plant, 300, g, noise=noise)
    xc, uvc = make_calibration_data(plant, 500, g, noise=noise)
    for k, cam in enumerate(plant.rig.cameras):
        est, report = calibrate(xw, uv[k], **SENSOR)
        floor = reprojection_error(cam, xw, uv[k])["mean"]  # ~0.53 px
        assert report["train_px"]["mean"] <= floor + 0.005, (report["train_px"], floor)
        check = reprojection_error(est, xc, uvc[k])["mean"]
        assert check <= reprojection_error(cam, xc, uvc[k])["mean"] + 0.03
        exact = reprojection_error(est, xc, project(cam, xc))  # model error alone
        assert exact["mean"] < 0.15 and exact["max"] < 1.0, exact
        pe = parameter_errors(est, cam)
        assert pe["f_rel"] < 0.01 and pe["rotation_rad"] < 0.02 and pe["eye_mm"] < 10, pe


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------
def test_too_few_points(rig):
    cam = rig.cameras[0]
    xw = points_in_view(cam, 5, seed=2)
    with pytest.raises(DataError, match=r"at least 7 points, got 5"):
        calibrate(xw, project(cam, xw), **SENSOR)


def test_coplanar_points(rig):
    cam = rig.cameras[0]
    xw = points_in_view(cam, 100, seed=2)
    xw[:, 2] = 0.2  # all on the plane z = 0.2 m
    with pytest.raises(DataError, match="coplanar"):
        tsai_linear(xw, project(cam, xw), **SENSOR)


def test_points_behind_camera(rig):
    """Points mirrored through the camera centre project to the same pixels (pinhole) but lie
    behind the camera: the linear stage finds the camera and refuses them."""
    cam = rig.cameras[0]
    xw = points_in_view(cam, 100, seed=4)
    uv = project(cam, xw)
    eye = cam.position().detach()
    xw[:8] = 2 * eye - xw[:8]
    with pytest.raises(DataError, match=r"8 of 100 points are behind the camera"):
        calibrate(xw, uv, **SENSOR)


def test_shapes_and_non_finite():
    xw = torch.rand(10, 3, dtype=F64)
    with pytest.raises(DataError, match=r"uv must have shape \[N, 2\], got \[10, 3\]"):
        check_points(xw, torch.rand(10, 3))
    with pytest.raises(DataError, match="same number of points, got 10 and 9"):
        check_points(xw, torch.rand(9, 2))
    uv = torch.rand(10, 2, dtype=F64)
    uv[3, 1] = float("nan")
    with pytest.raises(DataError, match="non-finite.*row 3"):
        check_points(xw, uv)


def test_csv_round_trip_and_errors(tmp_path, rig):
    cam = rig.cameras[0]
    xw = points_in_view(cam, 12, seed=6)
    uv = project(cam, xw)
    p = tmp_path / "pts.csv"
    write_points_csv(p, xw, uv)
    a, b = read_points_csv(p)
    assert torch.equal(a, xw) and torch.equal(b, uv)  # 17 significant digits round-trip

    lines = p.read_text().splitlines()
    bad = list(lines)
    bad[4] = "0.1,0.2,nan,100,100"
    (tmp_path / "nan.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(DataError, match=r"nan\.csv' line 5, column zw: 'nan' is not a finite"):
        read_points_csv(tmp_path / "nan.csv")
    bad[4] = "0.1,0.2,0.3,abc,100"
    (tmp_path / "text.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(DataError, match=r"line 5, column xf: 'abc' is not a number"):
        read_points_csv(tmp_path / "text.csv")
    (tmp_path / "nohead.csv").write_text("\n".join(lines[1:]) + "\n")
    with pytest.raises(DataError, match=r"line 1: expected the header xw,yw,zw,xf,yf"):
        read_points_csv(tmp_path / "nohead.csv")
    bad[4] = "0.1,0.2,0.3,100"
    (tmp_path / "short.csv").write_text("\n".join(bad) + "\n")
    with pytest.raises(DataError, match=r"line 5: expected 5 cells"):
        read_points_csv(tmp_path / "short.csv")
    with pytest.raises(DataError, match="cannot read points file"):
        read_points_csv(tmp_path / "missing.csv")


# ---------------------------------------------------------------------------------------------
# the CLI: all runs started at once, one torch thread each (see test_cli_plant.py)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory, rig):
    tmp = tmp_path_factory.mktemp("cli_calibrate")
    cam = offset_camera(rig.cameras[0])
    xw = points_in_view(cam, 80, seed=20)
    write_points_csv(tmp / "left.csv", xw, project(cam, xw))
    xc = points_in_view(cam, 40, seed=21)
    write_points_csv(tmp / "left_check.csv", xc, project(cam, xc))
    lines = (tmp / "left.csv").read_text().splitlines()
    lines[6] = "0.1,0.2,0.3,NaN,100"
    (tmp / "bad.csv").write_text("\n".join(lines) + "\n")
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    env.pop("HYDRA_FULL_ERROR", None)
    cmds = {
        "good": ["points=left.csv", "check=left_check.csv", "hydra.run.dir=run_good"],
        "bad": ["points=bad.csv", "hydra.run.dir=run_bad"],
        "make": ["make_data=true", "n_points=30", "n_check=10", "out=made",
                 "hydra.run.dir=run_make"],
    }
    jobs = {k: subprocess.Popen([sys.executable, "-m", "vmc_torch.calibrate", *v], cwd=tmp,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
            for k, v in cmds.items()}
    out = {}
    try:
        for k, p in jobs.items():
            stdout, stderr = p.communicate(timeout=120)
            out[k] = (p.returncode, stdout, stderr)
    finally:
        for p in jobs.values():
            if p.poll() is None:
                p.kill()
    return tmp, cam, xc, out


def test_cli_good_csv(cli_runs):
    tmp, cam, xc, out = cli_runs
    rc, stdout, stderr = out["good"]
    assert rc == 0, stderr
    run = tmp / "run_good"
    entry = yaml.safe_load((run / "camera.yaml").read_text())
    loaded = TsaiCamera.from_config(entry, dtype=F64)
    assert loaded.name == "left"  # from the file name
    assert float((project(loaded, xc) - project(cam, xc)).abs().max()) < 1e-6
    res = json.loads((run / "calibration.json").read_text())
    assert set(PARAM_NAMES) <= set(res["params"])
    assert res["n_points"] == 80 and res["n_check"] == 40
    for key in ("train_px", "check_px"):
        assert set(res[key]) == {"mean", "max"} and res[key]["max"] < 1e-6
    assert math.isclose(res["params"]["cx"], 163.7, rel_tol=1e-6)


def test_cli_bad_csv_one_line_error(cli_runs):
    tmp, _, _, out = cli_runs
    rc, stdout, stderr = out["bad"]
    assert rc != 0
    assert "Traceback" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), stderr
    assert "bad.csv" in lines[0] and "line 7" in lines[0] and "column xf" in lines[0]
    assert not (tmp / "run_bad" / "camera.yaml").exists()


def test_cli_make_data(cli_runs):
    tmp, _, _, out = cli_runs
    rc, stdout, stderr = out["make"]
    assert rc == 0, stderr
    made = tmp / "made"
    for name in ("left", "right"):
        xw, uv = read_points_csv(made / f"{name}.csv")
        assert xw.shape == (30, 3) and torch.equal(uv, uv.round())
        assert read_points_csv(made / f"{name}_check.csv")[0].shape == (10, 3)
    true = StereoRig.from_yaml(made / "rig_true.yaml", dtype=F64)
    assert [c.name for c in true.cameras] == ["left", "right"]
