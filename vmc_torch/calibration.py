"""Tsai camera calibration (paper §2.3; Tsai 1987, after Reg Willson's implementation).

From N >= 7 non-coplanar world points x_w [N, 3] (m) and where one camera saw them, (x_f, y_f)
[N, 2] (px), estimate the 11 parameters of `vmc_torch.camera.TsaiCamera`
(rx, ry, rz, tx, ty, tz, f, kappa1, cx, cy, sx) given the sensor's dx, dy (mm per element) and the
image size (px):

1. `tsai_linear`: Tsai's two-stage method for non-coplanar points.
   Stage 1 (radial alignment, exact under radial distortion when the image centre is right): with
   the image centre (cx, cy) taken as the middle of the image unless given, X_d = (x_f - cx) dx
   (= sx x_d) and Y_d = (y_f - cy) dy (= y_d) satisfy X_d / Y_d = sx x_c / y_c, linear in the
   7 unknowns  U = (sx r1, sx r2, sx r3, sx Tx, r4, r5, r6) / Ty:
       X_d = [Y_d x_w, Y_d y_w, Y_d z_w, Y_d, -X_d x_w, -X_d y_w, -X_d z_w] . U
   |Ty| = 1 / ||U[4:7]||, sx = |Ty| ||U[0:3]||; the sign of Ty is the one for which the points
   land on the side of the image centre they were seen on (Tsai checks one point far from the
   centre; here every point votes, weighted by its distance from the centre). The third row of
   R is r1 x r2, and R is orthonormalised (nearest rotation, by SVD).
   Stage 2, distortion ignored: Y_d (r7 x_w + r8 y_w + r9 z_w + Tz) = f y_c (and the same with
   x_d = X_d / sx, x_c) is linear in (f, Tz); then (f, Tz, kappa1) are fitted by a few
   Gauss-Newton steps on x_u = x_d (1 + kappa1 r_d^2) in sensor coordinates (mm).
2. `refine`: full nonlinear least squares of all 11 parameters on the pixel residuals through the
   differentiable camera, by Levenberg-Marquardt on autograd Jacobians (`torch.func.jacfwd` of
   the residual vector w.r.t. the stacked parameter vector via `torch.func.functional_call`;
   damped normal equations (J^T J + lambda diag(J^T J)) dp = -J^T r; steps that do not lower the
   cost are rejected and lambda raised).

All computation is float64 on the CPU (calibration is a few hundred points); the cameras
returned are float64 (cast with `.to(dtype)` as needed). Bad input raises `DataError` with one
line naming the problem.

Also here: synthetic calibration data from a plant (`make_calibration_data`: the arm carries its
LED to random joint configurations and both cameras record it) and the points CSV format
(`read_points_csv`, `write_points_csv`): a header line `xw,yw,zw,xf,yf`, then one point a row,
world coordinates in metres and frame-buffer coordinates in pixels.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Dict, Tuple

import torch

from .camera import PARAM_NAMES, TsaiCamera, euler_from_rotation
from .errors import CameraError, DataError

__all__ = ["tsai_linear", "refine", "calibrate", "reprojection_error", "parameter_errors",
           "make_calibration_data", "read_points_csv", "write_points_csv", "check_points",
           "MIN_POINTS", "CSV_COLUMNS"]

MIN_POINTS = 7  # non-coplanar stage 1 has 7 unknowns
COPLANAR_RTOL = 1e-6  # smallest / largest singular value of the centred points
CSV_COLUMNS = ("xw", "yw", "zw", "xf", "yf")
_F64 = torch.float64


# ---------------------------------------------------------------------------------------------
# input checks
# ---------------------------------------------------------------------------------------------
def _tensor(a: Any, name: str, last: int) -> torch.Tensor:
    try:
        t = torch.as_tensor(a.detach().cpu() if torch.is_tensor(a) else a, dtype=_F64)
    except (TypeError, ValueError, RuntimeError):
        raise DataError(f"{name} must be an array of numbers of shape [N, {last}]") from None
    if t.dim() != 2 or t.shape[1] != last:
        raise DataError(f"{name} must have shape [N, {last}], got {list(t.shape)}")
    bad = ~torch.isfinite(t).all(dim=1)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        raise DataError(f"{name} has non-finite values (NaN or inf) in {int(bad.sum())} row(s), "
                        f"first at row {i}: {t[i].tolist()}")
    return t


def check_points(xw: Any, uv: Any, min_points: int = MIN_POINTS) -> Tuple[torch.Tensor, torch.Tensor]:
    """Validate calibration input: xw [N, 3] m and uv [N, 2] px, finite, N >= min_points,
    xw not all on one plane. Returns both as float64 CPU tensors; raises `DataError`."""
    xw, uv = _tensor(xw, "xw", 3), _tensor(uv, "uv", 2)
    if xw.shape[0] != uv.shape[0]:
        raise DataError(f"xw and uv must hold the same number of points, got {xw.shape[0]} "
                        f"and {uv.shape[0]}")
    n = xw.shape[0]
    if n < min_points:
        raise DataError(f"non-coplanar Tsai calibration needs at least {min_points} points, "
                        f"got {n}")
    s = torch.linalg.svdvals(xw - xw.mean(0))
    if not float(s[-1]) > COPLANAR_RTOL * float(s[0]):
        raise DataError(f"the {n} world points are coplanar (or collinear): smallest/largest "
                        f"singular value of the centred points {float(s[-1]) / max(float(s[0]), 1e-300):.2g}"
                        f" < {COPLANAR_RTOL:g}; non-coplanar Tsai calibration needs points "
                        f"spread in depth")
    return xw, uv


# ---------------------------------------------------------------------------------------------
# stage 1 + 2: Tsai's linear method
# ---------------------------------------------------------------------------------------------
def _nearest_rotation(M: torch.Tensor) -> torch.Tensor:
    U, _, Vh = torch.linalg.svd(M)
    R = U @ Vh
    if float(torch.linalg.det(R)) < 0:  # cannot happen with r3 = r1 x r2, kept for safety
        U = U.clone()
        U[:, -1] = -U[:, -1]
        R = U @ Vh
    return R


def _fit_f_tz_kappa(xc, yc, w, xd, yd, f, tz, iters: int = 30):
    """Gauss-Newton on r = f [xc, yc] / (w + Tz) - [xd, yd] (1 + kappa1 r_d^2) (mm) for
    (f, Tz, kappa1), from (f, Tz, 0). Returns floats (f, Tz, kappa1)."""
    a = torch.cat([xc, yc])  # camera-frame x, y (m)
    d = torch.cat([xd, yd])  # distorted sensor coords (mm)
    r2 = torch.cat([xd * xd + yd * yd] * 2)
    ww = torch.cat([w, w])
    p = torch.tensor([f, tz, 0.0], dtype=_F64)

    def resid(p):
        z = ww + p[1]
        return p[0] * a / z - d * (1 + p[2] * r2), z

    r, z = resid(p)
    cost = float(r @ r)
    for _ in range(iters):
        J = torch.stack([a / z, -p[0] * a / (z * z), -d * r2], 1)
        step = torch.linalg.lstsq(J, -r.unsqueeze(1)).solution.squeeze(1)
        t = 1.0
        for _ in range(20):  # step halving: keep the cost going down
            p_new = p + t * step
            r_new, z_new = resid(p_new)
            cost_new = float(r_new @ r_new)
            if math.isfinite(cost_new) and cost_new <= cost and bool((z_new > 0).all()):
                break
            t /= 2
        else:
            break
        done = cost - cost_new <= 1e-15 * max(cost, 1e-300)
        p, r, z, cost = p_new, r_new, z_new, cost_new
        if done:
            break
    return float(p[0]), float(p[1]), float(p[2])


def tsai_linear(xw: Any, uv: Any, *, width: int, height: int, dx: float, dy: float,
                cx: float | None = None, cy: float | None = None) -> Dict[str, float]:
    """Tsai's non-coplanar two-stage calibration (see the module docstring).

    xw [N, 3] world points (m), uv [N, 2] their frame-buffer coordinates (px), N >= 7, not
    coplanar; width, height (px) of the image; dx, dy (mm per sensor element). The image centre
    (cx, cy) is fixed at (width / 2, height / 2) unless given (stage 1 cannot estimate it).
    Returns {rx, ry, rz, tx, ty, tz, f, kappa1, cx, cy, sx} as floats. Raises `DataError` for
    bad or degenerate input, including points that end up behind the camera (z_c <= 0)."""
    xw, uv = check_points(xw, uv)
    n = xw.shape[0]
    for k, v in (("width", width), ("height", height), ("dx", dx), ("dy", dy)):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
            raise DataError(f"{k} must be a finite number > 0, got {v!r}")
    cx = width / 2 if cx is None else float(cx)
    cy = height / 2 if cy is None else float(cy)
    Xd = (uv[:, 0] - cx) * dx  # = sx x_d (mm), sx not known yet
    Yd = (uv[:, 1] - cy) * dy  # = y_d (mm)

    # stage 1: U = (sx r1, sx r2, sx r3, sx Tx, r4, r5, r6) / Ty
    M = torch.cat([Yd.unsqueeze(1) * xw, Yd.unsqueeze(1), -Xd.unsqueeze(1) * xw], 1)  # [N, 7]
    sv = torch.linalg.svdvals(M)
    if not float(sv[-1]) > 1e-12 * float(sv[0]):
        raise DataError(f"the {n} points do not determine the camera (stage 1 system is rank "
                        f"deficient); are the points spread over the image and in depth?")
    U = torch.linalg.lstsq(M, Xd.unsqueeze(1)).solution.squeeze(1)
    n2 = float(torch.linalg.norm(U[4:7]))
    if not n2 > 0:
        raise DataError("stage 1 found no solution (all points on the image centre row?)")
    ty = 1.0 / n2
    sx = ty * float(torch.linalg.norm(U[0:3]))
    if not sx > 0:
        raise DataError("stage 1 found sx = 0 (all points on the image centre column?)")

    def rows(ty):
        r1 = U[0:3] * ty / sx
        r2 = U[4:7] * ty
        tx = float(U[3]) * ty / sx
        return r1, r2, tx

    # sign of Ty: points must land on the side of the image centre they were seen on
    r1, r2, tx = rows(ty)
    xc, yc = xw @ r1 + tx, xw @ r2 + ty
    agree = (torch.sign(xc) == torch.sign(Xd)).to(_F64) * Xd.abs() \
        + (torch.sign(yc) == torch.sign(Yd)).to(_F64) * Yd.abs()
    if float(agree.sum()) < 0.5 * float((Xd.abs() + Yd.abs()).sum()):
        ty = -ty
        r1, r2, tx = rows(ty)
    R = _nearest_rotation(torch.stack([r1, r2, torch.linalg.cross(r1, r2)]))

    # stage 2: f, Tz ignoring distortion (both image axes), then f, Tz, kappa1
    xc, yc, w = xw @ R[0] + tx, xw @ R[1] + ty, xw @ R[2]
    xd = Xd / sx
    A = torch.cat([torch.stack([xc, -xd], 1), torch.stack([yc, -Yd], 1)])
    b = torch.cat([w * xd, w * Yd])
    f, tz = (float(v) for v in torch.linalg.lstsq(A, b.unsqueeze(1)).solution.squeeze(1))
    if not f > 0:
        raise DataError(f"the linear stage found a focal length f = {f:.4g} mm <= 0: the points "
                        f"and pixels are inconsistent (mirrored image, left-handed world frame, "
                        f"or mostly behind the camera?)")
    zc = w + tz
    behind = zc <= 0
    if bool(behind.any()):
        i = int(behind.nonzero()[0, 0])
        raise DataError(f"{int(behind.sum())} of {n} points are behind the camera (z_c <= 0) "
                        f"after the linear stage, first at row {i}: xw {xw[i].tolist()} m")
    f, tz, kappa1 = _fit_f_tz_kappa(xc, yc, w, xd, Yd, f, tz)
    if not f > 0 or not bool((w + tz > 0).all()):
        raise DataError(f"the linear stage's (f, Tz, kappa1) fit failed (f = {f:.4g} mm); "
                        f"points behind the camera or grossly wrong pixels?")
    rx, ry, rz = euler_from_rotation(R)
    return dict(rx=rx, ry=ry, rz=rz, tx=tx, ty=ty, tz=tz, f=f, kappa1=kappa1, cx=cx, cy=cy, sx=sx)


# ---------------------------------------------------------------------------------------------
# Levenberg-Marquardt on all 11 parameters
# ---------------------------------------------------------------------------------------------
def _camera64(camera: TsaiCamera) -> TsaiCamera:
    return TsaiCamera.from_config(camera.to_config(), dtype=_F64)


def reprojection_error(camera: TsaiCamera, xw: Any, uv: Any) -> Dict[str, float]:
    """Euclidean pixel distance between camera.project(xw) and uv: {mean, max} (px)."""
    xw, uv = _tensor(xw, "xw", 3), _tensor(uv, "uv", 2)
    if xw.shape[0] != uv.shape[0] or xw.shape[0] == 0:
        raise DataError(f"xw and uv must hold the same, non-zero number of points, got "
                        f"{xw.shape[0]} and {uv.shape[0]}")
    with torch.no_grad():
        e = torch.linalg.norm(_camera64(camera).project(xw) - uv, dim=1)
    return {"mean": float(e.mean()), "max": float(e.max())}


def refine(camera: TsaiCamera, xw: Any, uv: Any, iters: int = 50, *, ftol: float = 1e-12,
           return_info: bool = False):
    """Levenberg-Marquardt on all 11 parameters of `camera`, minimising the sum of squared
    pixel residuals project(xw) - uv (xw [N, 3] m, uv [N, 2] px).

    Each iteration: J = d r / d p by `torch.func.jacfwd` through `functional_call` (p the 11
    stacked parameters, in `PARAM_NAMES` order), solve (J^T J + lambda diag(J^T J)) dp = -J^T r,
    accept dp if it lowers the cost (lambda / 10) or reject it (lambda * 10, up to 12 tries).
    Stops after `iters` Jacobians, when an accepted step lowers the cost by less than
    ftol * cost, or when no damped step lowers it. Returns a new float64 camera (the input is
    untouched); with return_info=True, (camera, info) with iterations, cost_initial,
    cost_final (0.5 sum r^2, px^2), stop reason."""
    xw, uv = _tensor(xw, "xw", 3), _tensor(uv, "uv", 2)
    if xw.shape[0] != uv.shape[0]:
        raise DataError(f"xw and uv must hold the same number of points, got {xw.shape[0]} "
                        f"and {uv.shape[0]}")
    if 2 * xw.shape[0] < len(PARAM_NAMES):
        raise DataError(f"refining the {len(PARAM_NAMES)} camera parameters needs at least "
                        f"{(len(PARAM_NAMES) + 1) // 2} points, got {xw.shape[0]}")
    cam = _camera64(camera)
    names = PARAM_NAMES
    target = uv.reshape(-1)

    def residual(p: torch.Tensor) -> torch.Tensor:
        params = {k: p[i] for i, k in enumerate(names)}
        return torch.func.functional_call(cam, params, (xw,)).reshape(-1) - target

    def cost_of(p: torch.Tensor) -> float:
        if not (float(p[6]) > 0 and float(p[10]) > 0):  # f, sx must stay positive
            return math.inf
        with torch.no_grad():
            r = residual(p)
        c = 0.5 * float(r @ r)
        return c if math.isfinite(c) else math.inf

    jac = torch.func.jacfwd(residual)
    p = torch.stack([getattr(cam, k).detach() for k in names]).clone()
    cost = cost_of(p)
    if not math.isfinite(cost):
        raise DataError("the initial camera does not project the points (non-finite residuals)")
    info: Dict[str, Any] = {"cost_initial": cost, "iterations": 0, "reason": "max_iters"}
    lam = 1e-3
    eye = torch.eye(len(names), dtype=_F64)
    for it in range(int(iters)):
        if cost <= 1e-28 * target.numel():
            info["reason"] = "exact_fit"
            break
        with torch.no_grad():
            r = residual(p)
            J = jac(p)  # [2N, 11]
        g = J.T @ r
        H = J.T @ J
        D = torch.diag(H).clamp_min(1e-12 * float(torch.diag(H).max()))
        info["iterations"] = it + 1
        accepted = False
        for _ in range(12):
            try:
                dp = torch.linalg.solve(H + lam * torch.diag(D) + 1e-300 * eye, -g)
            except RuntimeError:
                lam *= 10
                continue
            p_new = p + dp
            cost_new = cost_of(p_new)
            if cost_new < cost:
                accepted = True
                break
            lam *= 10
        if not accepted:
            info["reason"] = "no_decrease"
            break
        small = cost - cost_new <= ftol * cost
        p, cost = p_new, cost_new
        lam = max(lam / 10, 1e-12)
        if small:
            info["reason"] = "converged"
            break
    info["cost_final"] = cost
    info["lambda"] = lam
    vals = {k: float(p[i]) for i, k in enumerate(names)}
    try:
        out = TsaiCamera(**vals, dx=float(cam.dx), dy=float(cam.dy), width=cam.width,
                         height=cam.height, name=cam.name, dtype=_F64)
    except CameraError as e:
        raise DataError(f"refinement produced an invalid camera: {e}") from None
    return (out, info) if return_info else out


# ---------------------------------------------------------------------------------------------
# both stages
# ---------------------------------------------------------------------------------------------
def calibrate(xw: Any, uv: Any, *, width: int, height: int, dx: float, dy: float,
              name: str = "camera", iters: int = 50, cx: float | None = None,
              cy: float | None = None) -> Tuple[TsaiCamera, Dict[str, Any]]:
    """`tsai_linear` then `refine`. Returns the float64 camera and a report:
    {n_points, linear: {11 params}, linear_px: {mean, max}, train_px: {mean, max},
    lm: {iterations, cost_initial, cost_final, reason, lambda}}."""
    xw, uv = check_points(xw, uv)
    lin = tsai_linear(xw, uv, width=width, height=height, dx=dx, dy=dy, cx=cx, cy=cy)
    try:
        cam0 = TsaiCamera(**lin, dx=dx, dy=dy, width=width, height=height, name=name, dtype=_F64)
    except CameraError as e:
        raise DataError(f"the linear stage produced an invalid camera: {e}") from None
    cam, info = refine(cam0, xw, uv, iters=iters, return_info=True)
    report = {"n_points": int(xw.shape[0]), "linear": lin,
              "linear_px": reprojection_error(cam0, xw, uv),
              "train_px": reprojection_error(cam, xw, uv), "lm": info}
    return cam, report


def parameter_errors(est: TsaiCamera, true: TsaiCamera) -> Dict[str, float]:
    """How far `est` is from `true`: f_rel = |df| / f, kappa1_abs (1/mm^2), rotation_rad (angle
    of R_est R_true^T), t_mm = ||T_est - T_true|| (mm), eye_mm (camera centre distance, mm),
    cx_px, cy_px, sx_rel."""
    with torch.no_grad():
        e, t = _camera64(est), _camera64(true)
        dR = e.rotation() @ t.rotation().T
        cos = ((torch.trace(dR) - 1) / 2).clamp(-1, 1)
        # well conditioned at small angles: sin from the skew part
        skew = torch.stack([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        ang = math.atan2(float(torch.linalg.norm(skew)), float(cos))
        return {"f_rel": abs(float(e.f - t.f)) / float(t.f),
                "kappa1_abs": abs(float(e.kappa1 - t.kappa1)),
                "rotation_rad": ang,
                "t_mm": 1000 * float(torch.linalg.norm(e.translation() - t.translation())),
                "eye_mm": 1000 * float(torch.linalg.norm(e.position() - t.position())),
                "cx_px": abs(float(e.cx - t.cx)), "cy_px": abs(float(e.cy - t.cy)),
                "sx_rel": abs(float(e.sx - t.sx)) / float(t.sx)}


# ---------------------------------------------------------------------------------------------
# synthetic data from the plant
# ---------------------------------------------------------------------------------------------
def make_calibration_data(plant, n: int, generator: torch.Generator | None = None,
                          noise=None, chunk: int = 4096) -> Tuple[torch.Tensor, torch.Tensor]:
    """The arm carries its LED to n random joint configurations and both cameras record it.

    Joint angles are drawn uniformly within the plant's limits; configurations whose end
    effector is in front of and inside the image of both cameras are kept (anywhere, not only in
    the workspace box) until n are kept; both cameras of `plant.rig` project them and the
    measurements get sensor noise `noise` (a `vmc_torch.plant.SensorNoise`: Gaussian centroid
    noise of std_px, then optional rounding to whole pixels; default: the plant's own).
    Returns xw [n, 3] (m, exact) and uv [2, n, 2] (px, camera k's measurements in uv[k]), in the
    plant's dtype and device. Reproducible from `generator` (on the plant's device)."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise DataError(f"make_calibration_data needs n >= 1 points, got {n}")
    noise = plant.noise if noise is None else noise
    cams = list(plant.rig.cameras)
    _, xw = plant.sample_where(n, plant.rig.visible, generator, chunk, "puts the end effector in both images",
                               "make_calibration_data")
    with torch.no_grad():
        uv = torch.stack([c.project(xw) for c in cams])  # [2, n, 2]
    if noise.std_px > 0:
        uv = uv + noise.std_px * torch.randn(uv.shape, generator=generator, device=uv.device,
                                             dtype=uv.dtype)
    if noise.round_px:
        uv = torch.round(uv)
    return xw, uv


# ---------------------------------------------------------------------------------------------
# the points CSV: xw,yw,zw,xf,yf
# ---------------------------------------------------------------------------------------------
def read_points_csv(path: str | Path) -> Tuple[torch.Tensor, torch.Tensor]:
    """Read a points file: header `xw,yw,zw,xf,yf` (required, in this order), then one point a
    row (m, m, m, px, px); blank lines are skipped. Returns xw [N, 3], uv [N, 2] float64.
    Raises `DataError` naming the file, line and column for anything that is not a finite
    number, a missing header, a row with the wrong number of cells, or an empty file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DataError(f"cannot read points file {str(path)!r}: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise DataError(f"points file {str(path)!r} is not a text file") from None
    rows = []
    header_seen = False
    for lineno, cells in enumerate(csv.reader(text.splitlines()), start=1):
        if not cells or all(not c.strip() for c in cells):
            continue
        cells = [c.strip() for c in cells]
        if not header_seen:
            if tuple(c.lower() for c in cells) != CSV_COLUMNS:
                raise DataError(f"points file {str(path)!r} line {lineno}: expected the header "
                                f"{','.join(CSV_COLUMNS)}, got {','.join(cells)[:80]!r}")
            header_seen = True
            continue
        if len(cells) != len(CSV_COLUMNS):
            raise DataError(f"points file {str(path)!r} line {lineno}: expected "
                            f"{len(CSV_COLUMNS)} cells ({','.join(CSV_COLUMNS)}), got {len(cells)}")
        vals = []
        for col, c in zip(CSV_COLUMNS, cells):
            try:
                v = float(c)
            except ValueError:
                raise DataError(f"points file {str(path)!r} line {lineno}, column {col}: "
                                f"{c[:40]!r} is not a number") from None
            if not math.isfinite(v):
                raise DataError(f"points file {str(path)!r} line {lineno}, column {col}: "
                                f"{c!r} is not a finite number")
            vals.append(v)
        rows.append(vals)
    if not header_seen:
        raise DataError(f"points file {str(path)!r} is empty; expected the header "
                        f"{','.join(CSV_COLUMNS)} and one point a row")
    if not rows:
        raise DataError(f"points file {str(path)!r} has a header but no points")
    t = torch.tensor(rows, dtype=_F64)
    return t[:, :3], t[:, 3:]


def write_points_csv(path: str | Path, xw: Any, uv: Any) -> None:
    """Write xw [N, 3] (m) and uv [N, 2] (px) as a points file (see `read_points_csv`);
    values written with 17 significant digits (float64 round trip)."""
    xw, uv = _tensor(xw, "xw", 3), _tensor(uv, "uv", 2)
    if xw.shape[0] != uv.shape[0]:
        raise DataError(f"xw and uv must hold the same number of points, got {xw.shape[0]} "
                        f"and {uv.shape[0]}")
    lines = [",".join(CSV_COLUMNS)]
    for a, b in zip(xw.tolist(), uv.tolist()):
        lines.append(",".join(f"{v:.17g}" for v in a + b))
    Path(path).write_text("\n".join(lines) + "\n")
