"""Tsai calibration (vmc_torch.calibration) versus the number of points, and versus OpenCV.

    python scripts/bench_calibration.py [--ns 10,30,100,1000] [--trials 5] [--n-check 1000]
                                        [--noise-px 0.3] [--no-round] [--seed 0]

Data: the default plant (PowerCube URDF + conf/camera/default.yaml); the arm carries its LED to
random joint configurations seen by both cameras (`make_calibration_data`), 0.3 px Gaussian
centroid noise then whole-pixel rounding. Each trial calibrates both cameras on N points and
checks on n_check held-out points; numbers are means over trials x 2 cameras.

Columns: |df|/f; |dkappa1| (1/mm^2); rotation error (angle of R_est R_true^T, mrad); |dT| (mm,
world->camera translation); eye (camera centre, mm); train_px / check_px: mean reprojection error
on the (noisy) training / held-out measurements; exact_px: mean distance from the exact
(noise-free) projections of the held-out points, i.e. the model error alone; true_px: the TRUE
camera's mean error on the same noisy training measurements (the noise floor).

OpenCV (if importable): `cv2.calibrateCamera` on the same points as one view of a 3-D rig with
CALIB_USE_INTRINSIC_GUESS (guess: fx = fy = f/dx = 400 px, principal point at the image centre,
the nominal lens), radial k1 only (k2, k3 fixed at 0, zero tangential distortion): the same
11 degrees of freedom as Tsai's model (fx, fy ~ f and sx; cx, cy; k1; R; T). OpenCV's k1 acts on
normalised coordinates and distorts x_d = x_u (1 + k1 r_u^2), the opposite direction from Tsai's
x_u = x_d (1 + kappa1 r_d^2), so only reprojection errors are compared.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

from vmc_torch.calibration import calibrate, make_calibration_data, parameter_errors, reprojection_error
from vmc_torch.errors import DataError
from vmc_torch.plant import Plant, SensorNoise


def opencv_calibrate(cv2, np, cam, xw, uv, xc, uvc, exact):
    """Returns (train_px, check_px, exact_px) mean errors, or raises cv2.error."""
    obj = [xw.numpy().astype(np.float32).reshape(-1, 1, 3)]
    img = [uv.numpy().astype(np.float32).reshape(-1, 1, 2)]
    c = cam.to_config()
    fx, fy = c["f"] / c["dx"], c["f"] / c["dy"]
    K = np.array([[fx, 0, cam.width / 2], [0, fy, cam.height / 2], [0, 0, 1]], dtype=np.float64)
    dist = np.zeros(5)
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
             | cv2.CALIB_ZERO_TANGENT_DIST)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    _, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (cam.width, cam.height), K, dist,
                                                   flags=flags, criteria=crit)

    def err(x, u):
        p, _ = cv2.projectPoints(x.numpy().reshape(-1, 1, 3), rvecs[0], tvecs[0], K, dist)
        return float(np.linalg.norm(p.reshape(-1, 2) - u.numpy(), axis=1).mean())

    return err(xw, uv), err(xc, uvc), err(xc, exact)


def mean(v):
    v = [x for x in v if x is not None]
    return statistics.fmean(v) if v else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ns", default="10,30,100,1000")
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--n-check", type=int, default=1000)
    ap.add_argument("--noise-px", type=float, default=0.3)
    ap.add_argument("--no-round", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ns = [int(s) for s in args.ns.split(",")]
    noise = SensorNoise(args.noise_px, not args.no_round)
    torch.set_num_threads(min(4, os.cpu_count() or 1))
    try:
        import cv2
        import numpy as np
    except ImportError as e:
        cv2 = np = None
        cv_note = f"OpenCV not importable ({e}); skipping the OpenCV comparison"
    else:
        cv_note = f"OpenCV {cv2.__version__}"

    plant = Plant.default(dtype=torch.float64)
    cams = list(plant.rig.cameras)
    print("# Tsai calibration vs number of points\n")
    print(f"default plant rig ({', '.join(c.name for c in cams)}), noise {noise.std_px} px Gaussian"
          f"{' + whole-pixel rounding' if noise.round_px else ''}, {args.trials} trials x "
          f"{len(cams)} cameras per N, {args.n_check} held-out points; {cv_note}\n")
    rows, cv_rows = [], []
    for n in ns:
        acc = {k: [] for k in ("f_rel", "kappa1_abs", "rot_mrad", "t_mm", "eye_mm", "train",
                               "check", "exact", "true", "linear", "secs", "cv_train",
                               "cv_check", "cv_exact", "cv_secs")}
        fails, cv_fails = 0, 0
        for trial in range(args.trials):
            g = torch.Generator().manual_seed(1000 * args.seed + 17 * n + trial)
            xw, uv = make_calibration_data(plant, n, g, noise=noise)
            xc, uvc = make_calibration_data(plant, args.n_check, g, noise=noise)
            for k, cam in enumerate(cams):
                with torch.no_grad():
                    exact = cam.project(xc)
                t0 = time.perf_counter()
                try:
                    est, rep = calibrate(xw, uv[k], width=cam.width, height=cam.height,
                                         dx=float(cam.dx), dy=float(cam.dy), name=cam.name)
                except DataError as e:
                    fails += 1
                    print(f"  N={n} trial {trial} {cam.name}: {e}", file=sys.stderr)
                    continue
                acc["secs"].append(time.perf_counter() - t0)
                pe = parameter_errors(est, cam)
                acc["f_rel"].append(pe["f_rel"])
                acc["kappa1_abs"].append(pe["kappa1_abs"])
                acc["rot_mrad"].append(1000 * pe["rotation_rad"])
                acc["t_mm"].append(pe["t_mm"])
                acc["eye_mm"].append(pe["eye_mm"])
                acc["train"].append(rep["train_px"]["mean"])
                acc["linear"].append(rep["linear_px"]["mean"])
                acc["check"].append(reprojection_error(est, xc, uvc[k])["mean"])
                acc["exact"].append(reprojection_error(est, xc, exact)["mean"])
                acc["true"].append(reprojection_error(cam, xw, uv[k])["mean"])
                if cv2 is not None:
                    t0 = time.perf_counter()
                    try:
                        a, b, c = opencv_calibrate(cv2, np, cam, xw, uv[k], xc, uvc[k], exact)
                    except cv2.error as e:
                        cv_fails += 1
                        print(f"  N={n} trial {trial} {cam.name}: OpenCV failed: "
                              f"{str(e).strip().splitlines()[-1]}", file=sys.stderr)
                        continue
                    acc["cv_secs"].append(time.perf_counter() - t0)
                    acc["cv_train"].append(a)
                    acc["cv_check"].append(b)
                    acc["cv_exact"].append(c)
        m = {k: mean(v) for k, v in acc.items()}
        rows.append((n, m, fails))
        cv_rows.append((n, m, cv_fails))

    print("| N | \\|df\\|/f | \\|dkappa1\\| (1/mm²) | rotation (mrad) | \\|dT\\| (mm) | eye (mm) "
          "| linear train_px | train_px | true_px | check_px | exact_px | s/calib | failed |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, m, fails in rows:
        print(f"| {n} | {m['f_rel']:.2e} | {m['kappa1_abs']:.2e} | {m['rot_mrad']:.3f} | "
              f"{m['t_mm']:.2f} | {m['eye_mm']:.2f} | {m['linear']:.3f} | {m['train']:.3f} | "
              f"{m['true']:.3f} | {m['check']:.3f} | {m['exact']:.3f} | {m['secs']:.3f} | {fails} |")
    if cv2 is None:
        print(f"\n{cv_note}")
        return
    print(f"\n# Side by side with OpenCV cv2.calibrateCamera ({cv_note}, 3-D rig as one view, "
          f"intrinsic guess, k1 only)\n")
    print("| N | Tsai train_px | OpenCV train_px | Tsai check_px | OpenCV check_px | "
          "Tsai exact_px | OpenCV exact_px | Tsai s | OpenCV s | OpenCV failed |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, m, cv_fails in cv_rows:
        print(f"| {n} | {m['train']:.3f} | {m['cv_train']:.3f} | {m['check']:.3f} | "
              f"{m['cv_check']:.3f} | {m['exact']:.3f} | {m['cv_exact']:.3f} | {m['secs']:.3f} | "
              f"{m['cv_secs']:.4f} | {cv_fails} |")


if __name__ == "__main__":
    main()
