"""Differentiable Tsai camera and a two-camera rig (paper §2.3; Tsai 1987).

World frame: metres, robot base at the origin, z up. Camera frame: z forward along the optical axis,
x right and y down in the image. Sensor coordinates are mm, frame-buffer coordinates px.

Chain for a world point x_w [..., 3] (m) -> (x_f, y_f) [..., 2] (px):

    x_c = R x_w + T                          world -> camera (R = Rz(rz) Ry(ry) Rx(rx))
    x_u = f x_c / z_c,  y_u = f y_c / z_c    pinhole, undistorted sensor coords (mm)
    x_u = x_d (1 + kappa1 r_d^2)             Tsai's radial distortion, r_d^2 = x_d^2 + y_d^2
    x_f = sx x_d / dx + cx,  y_f = y_d / dy + cy     paper Eq. (2)

The 11 calibrated quantities (rx, ry, rz, tx, ty, tz, f, kappa1, cx, cy, sx) are scalar
`nn.Parameter`s so calibration can fit them by gradient descent; dx, dy (mm per sensor element) are
buffers, width, height (px) plain ints.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from vmc_torch.errors import CameraError, check_last_dim

__all__ = ["TsaiCamera", "StereoRig", "rotation_matrix", "euler_from_rotation", "NEWTON_STEPS"]

# Newton steps used to invert Tsai's distortion; from s=1 the error after n steps is ~ a^(2^n),
# a = kappa1 r_u^2 (a ~ 0.05 at the corner of the default rig: 8 steps are far past float64).
NEWTON_STEPS = 8
FAST_NEWTON_STEPS = 4  # FrozenRig, from s = 1 / (1 + a)

PARAM_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz", "f", "kappa1", "cx", "cy", "sx")
EXPLICIT_KEYS = ("name",) + PARAM_NAMES + ("dx", "dy", "width", "height")
LOOK_AT_KEYS = ("name", "eye", "target", "up", "f", "kappa1", "dx", "dy", "width", "height",
                "sx", "cx", "cy")
_LOOK_AT_OPTIONAL = ("up", "sx", "cx", "cy", "name")
_POSITIVE = ("f", "dx", "dy", "sx")


# ---------------------------------------------------------------------------------------------
# rotations (Reg Willson's Tsai code convention)
# ---------------------------------------------------------------------------------------------
def rotation_matrix(rx: torch.Tensor, ry: torch.Tensor, rz: torch.Tensor) -> torch.Tensor:
    """World->camera rotation R = Rz(rz) @ Ry(ry) @ Rx(rx) from angles in rad.

    rx, ry, rz: tensors of one shape [...]; returns [..., 3, 3] (differentiable)."""
    sa, ca = torch.sin(rx), torch.cos(rx)
    sb, cb = torch.sin(ry), torch.cos(ry)
    sg, cg = torch.sin(rz), torch.cos(rz)
    r1, r2, r3 = cb * cg, cg * sa * sb - ca * sg, sa * sg + ca * cg * sb
    r4, r5, r6 = cb * sg, sa * sb * sg + ca * cg, ca * sb * sg - cg * sa
    r7, r8, r9 = -sb, cb * sa, ca * cb
    return torch.stack([
        torch.stack([r1, r2, r3], -1),
        torch.stack([r4, r5, r6], -1),
        torch.stack([r7, r8, r9], -1),
    ], -2)


def euler_from_rotation(R: Sequence[Sequence[float]] | torch.Tensor) -> tuple[float, float, float]:
    """(rx, ry, rz) in rad with rotation_matrix(rx, ry, rz) == R, for one rotation R [3, 3].

    ry = -asin(r7) is computed as atan2(-r7, hypot(r1, r4)) (same value, well conditioned near
    |r7| = 1); rx = atan2(r8, r9), rz = atan2(r4, r1). At gimbal lock (cos ry = 0), rz = 0."""
    m = [[float(v) for v in row] for row in (R.tolist() if torch.is_tensor(R) else R)]
    r1, r2, r3 = m[0]
    r4 = m[1][0]
    r7, r8, r9 = m[2]
    cb = math.hypot(r1, r4)
    ry = math.atan2(-r7, cb)
    if cb > 1e-12:
        return math.atan2(r8, r9), ry, math.atan2(r4, r1)
    # gimbal lock: sb = +-1, take rz = 0, then r2 = sb*sa, r3 = sb*ca
    sb = -r7
    return math.atan2(sb * r2, sb * r3), ry, 0.0


# ---------------------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------------------
def _real(cam: str, key: str, v: Any) -> float:
    if torch.is_tensor(v) and v.numel() == 1:
        v = v.item()
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CameraError(f"camera '{cam}': {key} must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise CameraError(f"camera '{cam}': {key} must be finite, got {v}")
    return v


def _checked(cam: str, key: str, v: Any) -> float:
    v = _real(cam, key, v)
    if key in _POSITIVE and not v > 0:
        unit = {"f": " mm", "dx": " mm", "dy": " mm"}.get(key, "")
        raise CameraError(f"camera '{cam}': {key} must be > 0{unit}, got {v}")
    return v


def _size(cam: str, key: str, v: Any) -> int:
    if torch.is_tensor(v) and v.numel() == 1:
        v = v.item()
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (
            isinstance(v, float) and not v.is_integer()):
        raise CameraError(f"camera '{cam}': {key} must be a positive integer (px), got {v!r}")
    if not v > 0:
        raise CameraError(f"camera '{cam}': {key} must be a positive integer (px), got {v!r}")
    return int(v)


def _vec3(cam: str, key: str, v: Any) -> tuple[float, float, float]:
    if torch.is_tensor(v):
        v = v.tolist()
    if isinstance(v, (str, bytes, Mapping)) or not isinstance(v, Sequence) or len(v) != 3:
        raise CameraError(f"camera '{cam}': {key} must be a list of 3 numbers [x, y, z] (m), "
                          f"got {v!r}")
    return tuple(_real(cam, f"{key}[{i}]", c) for i, c in enumerate(v))


def _to_mapping(d: Any, what: str) -> Mapping:
    """Plain mappings only (the entry points convert their Hydra config)."""
    if not isinstance(d, Mapping):
        raise CameraError(f"{what} must be a mapping, got {type(d).__name__}")
    return d


# ---------------------------------------------------------------------------------------------
# one camera
# ---------------------------------------------------------------------------------------------
class TsaiCamera(nn.Module):
    """A Tsai (1987) camera: rigid transform, pinhole, one-term radial distortion, Eq. (2).

    Parameters (scalar `nn.Parameter`s): rx, ry, rz (rad), tx, ty, tz (m, world->camera
    translation), f (mm), kappa1 (1/mm^2), cx, cy (px), sx (dimensionless). Buffers: dx, dy
    (mm per sensor element). Attributes: width, height (px, ints), name.
    All methods take any leading batch shape; computation runs in the input's floating dtype on
    the input's device (the parameters are cast, differentiably), with no host sync.
    """

    def __init__(self, *, rx: float, ry: float, rz: float, tx: float, ty: float, tz: float,
                 f: float, kappa1: float, cx: float, cy: float, sx: float = 1.0,
                 dx: float, dy: float, width: int, height: int, name: str = "camera",
                 dtype: torch.dtype | None = None, device: torch.device | str | None = None):
        super().__init__()
        if not isinstance(name, str) or not name:
            raise CameraError(f"camera name must be a non-empty string, got {name!r}")
        self.name = name
        vals = dict(rx=rx, ry=ry, rz=rz, tx=tx, ty=ty, tz=tz, f=f, kappa1=kappa1, cx=cx, cy=cy,
                    sx=sx, dx=dx, dy=dy)
        vals = {k: _checked(name, k, v) for k, v in vals.items()}
        self.width = _size(name, "width", width)
        self.height = _size(name, "height", height)
        dtype = dtype or torch.get_default_dtype()
        for k in PARAM_NAMES:
            setattr(self, k, nn.Parameter(torch.tensor(vals[k], dtype=dtype, device=device)))
        self.register_buffer("dx", torch.tensor(vals["dx"], dtype=dtype, device=device))
        self.register_buffer("dy", torch.tensor(vals["dy"], dtype=dtype, device=device))

    # -- construction ---------------------------------------------------------------------------
    @classmethod
    def look_at(cls, eye: Sequence[float], target: Sequence[float],
                up: Sequence[float] = (0.0, 0.0, 1.0), *, f: float, kappa1: float, width: int,
                height: int, dx: float, dy: float, sx: float = 1.0, cx: float | None = None,
                cy: float | None = None, name: str = "camera", dtype: torch.dtype | None = None,
                device: torch.device | str | None = None) -> "TsaiCamera":
        """A camera at `eye` (m) whose optical axis points at `target` (m), image y pointing
        down relative to `up`. cx, cy default to the image centre (width/2, height/2)."""
        e, t, u = _vec3(name, "eye", eye), _vec3(name, "target", target), _vec3(name, "up", up)
        width, height = _size(name, "width", width), _size(name, "height", height)
        z = [t[i] - e[i] for i in range(3)]
        nz = math.sqrt(sum(c * c for c in z))
        if not nz > 1e-12:
            raise CameraError(f"camera '{name}': eye must differ from target, both {list(e)}")
        z = [c / nz for c in z]
        # camera x (right) = z × up, camera y (down) = z × x; R's rows are the camera axes
        x = [z[1] * u[2] - z[2] * u[1], z[2] * u[0] - z[0] * u[2], z[0] * u[1] - z[1] * u[0]]
        nx = math.sqrt(sum(c * c for c in x))
        if not nx > 1e-9 * max(1.0, math.sqrt(sum(c * c for c in u))):
            raise CameraError(f"camera '{name}': up {list(u)} must not be zero or parallel to the "
                              f"viewing direction {[round(c, 6) for c in z]}")
        x = [c / nx for c in x]
        y = [z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]]
        R = [x, y, z]
        rx, ry, rz = euler_from_rotation(R)
        T = [-sum(R[i][j] * e[j] for j in range(3)) for i in range(3)]
        return cls(rx=rx, ry=ry, rz=rz, tx=T[0], ty=T[1], tz=T[2], f=f, kappa1=kappa1,
                   cx=width / 2 if cx is None else cx, cy=height / 2 if cy is None else cy,
                   sx=sx, dx=dx, dy=dy, width=width, height=height, name=name, dtype=dtype,
                   device=device)

    @classmethod
    def from_config(cls, d: Mapping, *, default_name: str = "camera",
                    dtype: torch.dtype | None = None,
                    device: torch.device | str | None = None) -> "TsaiCamera":
        """A camera from one config entry, explicit form (keys of `EXPLICIT_KEYS`) or look-at
        form (`eye`, `target`, optional `up`, `sx`, `cx`, `cy`, plus f, kappa1, dx, dy, width,
        height). Raises `CameraError` naming the camera and key for anything wrong."""
        d = dict(_to_mapping(d, f"camera entry '{default_name}'"))
        name = d.get("name", default_name)
        if not isinstance(name, str) or not name:
            raise CameraError(f"camera '{default_name}': name must be a non-empty string, "
                              f"got {name!r}")
        look = "eye" in d or "target" in d
        allowed = LOOK_AT_KEYS if look else EXPLICIT_KEYS
        optional = _LOOK_AT_OPTIONAL if look else ("name", "sx")
        for k in d:
            if k not in allowed:
                form = "look-at" if look else "explicit"
                raise CameraError(f"camera '{name}': unknown key '{k}' for the {form} form; "
                                  f"expected one of {', '.join(allowed)}")
        for k in allowed:
            if k not in optional and k not in d:
                raise CameraError(f"camera '{name}': missing key '{k}'")
        d.pop("name", None)
        if look:
            return cls.look_at(d.pop("eye"), d.pop("target"), d.pop("up", (0.0, 0.0, 1.0)),
                               name=name, dtype=dtype, device=device, **d)
        return cls(name=name, dtype=dtype, device=device, **d)

    def to_config(self) -> dict:
        """The explicit config entry (plain Python floats/ints) that rebuilds this camera."""
        out: dict[str, Any] = {"name": self.name}
        for k in PARAM_NAMES:
            out[k] = float(getattr(self, k).detach().cpu())
        out["dx"], out["dy"] = float(self.dx.cpu()), float(self.dy.cpu())
        out["width"], out["height"] = self.width, self.height
        return out

    # -- geometry -------------------------------------------------------------------------------
    def _p(self, k: str, like: torch.Tensor) -> torch.Tensor:
        p = getattr(self, k)
        dtype = like.dtype if like.is_floating_point() else p.dtype
        return p.to(device=like.device, dtype=dtype)

    def rotation(self, like: torch.Tensor | None = None) -> torch.Tensor:
        """World->camera rotation R [3, 3] (dtype/device of `like` if given, else parameters')."""
        like = self.rx if like is None else like
        return rotation_matrix(self._p("rx", like), self._p("ry", like), self._p("rz", like))

    def translation(self, like: torch.Tensor | None = None) -> torch.Tensor:
        """World->camera translation T [3] (m)."""
        like = self.tx if like is None else like
        return torch.stack([self._p("tx", like), self._p("ty", like), self._p("tz", like)])

    def position(self) -> torch.Tensor:
        """Camera centre (eye) in world coordinates, -R^T T [3] (m)."""
        return -(self.rotation().transpose(0, 1) @ self.translation())

    def _float(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.as_tensor(x)
        return x if x.is_floating_point() else x.to(self.rx.dtype)

    def world_to_camera(self, x: torch.Tensor) -> torch.Tensor:
        """x_c = R x_w + T. x: [..., 3] world (m) -> [..., 3] camera frame (m)."""
        check_last_dim(x, 3, "x")
        x = self._float(x)
        R, T = self.rotation(x), self.translation(x)
        return x @ R.transpose(0, 1) + T

    def distort(self, xy_u: torch.Tensor) -> torch.Tensor:
        """Undistorted -> distorted sensor coords, [..., 2] mm -> [..., 2] mm.

        Inverts Tsai's model x_u = x_d (1 + kappa1 r_d^2): the scale s = r_d / r_u solves
        s (1 + a s^2) = 1, a = kappa1 r_u^2, by NEWTON_STEPS Newton steps from s = 1 (fixed count:
        differentiable, smooth at r_u = 0). For kappa1 > 0 (barrel) the root is unique and Newton
        converges monotonically; for kappa1 < 0 a root exists only where a >= -4/27."""
        check_last_dim(xy_u, 2, "xy_u")
        xy_u = self._float(xy_u)
        a = self._p("kappa1", xy_u) * (xy_u * xy_u).sum(-1)
        s = torch.ones_like(a)
        for _ in range(NEWTON_STEPS):
            s2 = s * s
            s = s - (s * (1 + a * s2) - 1) / (1 + 3 * a * s2)
        return xy_u * s.unsqueeze(-1)

    def undistort(self, xy_d: torch.Tensor) -> torch.Tensor:
        """Tsai's forward distortion formula x_u = x_d (1 + kappa1 r_d^2): [..., 2] mm -> mm."""
        check_last_dim(xy_d, 2, "xy_d")
        xy_d = self._float(xy_d)
        r2 = (xy_d * xy_d).sum(-1, keepdim=True)
        return xy_d * (1 + self._p("kappa1", xy_d) * r2)

    def sensor_to_pixel(self, xy_d: torch.Tensor) -> torch.Tensor:
        """Paper Eq. (2): x_f = sx x_d / dx + cx, y_f = y_d / dy + cy. [..., 2] mm -> px."""
        check_last_dim(xy_d, 2, "xy_d")
        xy_d = self._float(xy_d)
        xf = self._p("sx", xy_d) * xy_d[..., 0] / self.dx.to(xy_d) + self._p("cx", xy_d)
        yf = xy_d[..., 1] / self.dy.to(xy_d) + self._p("cy", xy_d)
        return torch.stack([xf, yf], -1)

    def pixel_to_sensor(self, uv: torch.Tensor) -> torch.Tensor:
        """Inverse of Eq. (2): [..., 2] px -> distorted sensor coords [..., 2] mm."""
        check_last_dim(uv, 2, "uv")
        uv = self._float(uv)
        xd = (uv[..., 0] - self._p("cx", uv)) * self.dx.to(uv) / self._p("sx", uv)
        yd = (uv[..., 1] - self._p("cy", uv)) * self.dy.to(uv)
        return torch.stack([xd, yd], -1)

    def project_camera(self, x_c: torch.Tensor) -> torch.Tensor:
        """Camera-frame points [..., 3] (m) -> frame-buffer pixels [..., 2]."""
        check_last_dim(x_c, 3, "x_c")
        x_c = self._float(x_c)
        xy_u = self._p("f", x_c) * x_c[..., :2] / x_c[..., 2:3]  # pinhole, mm
        return self.sensor_to_pixel(self.distort(xy_u))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """World points [..., 3] (m) -> frame-buffer pixels (x_f, y_f) [..., 2].

        Meaningful only where z_c > 0 (see `visible`); differentiable in x and all 11 parameters."""
        return self.project_camera(self.world_to_camera(x))

    forward = project

    def visible(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] world (m) -> [...] bool: in front (z_c > 0) and 0 <= x_f <= width,
        0 <= y_f <= height."""
        x_c = self.world_to_camera(x)
        uv = self.project_camera(x_c)
        return ((x_c[..., 2] > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= self.width)
                & (uv[..., 1] >= 0) & (uv[..., 1] <= self.height))

    def extra_repr(self) -> str:
        return f"name={self.name!r}, width={self.width}, height={self.height}"


# ---------------------------------------------------------------------------------------------
# two cameras
# ---------------------------------------------------------------------------------------------
DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "conf" / "camera" / "default.yaml"


class StereoRig(nn.Module):
    """Two fixed Tsai cameras; 4-D image coordinates u = (x1, y1, x2, y2) in px (paper §2.1)."""

    def __init__(self, cameras: Sequence[TsaiCamera]):
        super().__init__()
        cameras = list(cameras)
        if len(cameras) != 2:
            raise CameraError(f"a stereo rig needs exactly 2 cameras, got {len(cameras)}")
        for c in cameras:
            if not isinstance(c, TsaiCamera):
                raise CameraError(f"rig cameras must be TsaiCamera, got {type(c).__name__}")
        self.cameras = nn.ModuleList(cameras)
        p = cameras[0].rx
        self.register_buffer("_image_size", torch.tensor(
            [cameras[0].width, cameras[0].height, cameras[1].width, cameras[1].height],
            dtype=p.dtype, device=p.device), persistent=False)

    @property
    def image_size(self) -> torch.Tensor:
        """(w1, h1, w2, h2) [4] as floats (px), e.g. to normalise pixel coordinates."""
        return self._image_size

    @classmethod
    def from_config(cls, cfg: Mapping, *, dtype: torch.dtype | None = None,
                    device: torch.device | str | None = None) -> "StereoRig":
        """A rig from `{cameras: [entry, entry]}` (see `TsaiCamera.from_config` for entries)."""
        cfg = _to_mapping(cfg, "camera config")
        for k in cfg:
            if k != "cameras":
                raise CameraError(f"camera config: unknown key '{k}'; expected 'cameras'")
        cams = cfg.get("cameras")
        if isinstance(cams, (str, bytes, Mapping)) or not isinstance(cams, Sequence):
            raise CameraError(f"camera config: 'cameras' must be a list of 2 camera entries, "
                              f"got {cams!r}")
        if len(cams) != 2:
            raise CameraError(f"camera config: 'cameras' must list exactly 2 cameras, "
                              f"got {len(cams)}")
        return cls([TsaiCamera.from_config(c, default_name=f"camera{i + 1}", dtype=dtype,
                                           device=device) for i, c in enumerate(cams)])

    @classmethod
    def from_yaml(cls, path: str | Path, **kw) -> "StereoRig":
        """A rig from a YAML file holding `cameras: [...]` (e.g. conf/camera/default.yaml)."""
        import yaml
        path = Path(path)
        try:
            cfg = yaml.safe_load(path.read_text())
        except OSError as e:
            raise CameraError(f"cannot read camera file {str(path)!r}: {e.strerror}") from None
        except yaml.YAMLError as e:
            raise CameraError(f"camera file {str(path)!r} is not valid YAML: "
                              f"{str(e).splitlines()[0]}") from None
        return cls.from_config(cfg if cfg is not None else {}, **kw)

    @classmethod
    def default(cls, **kw) -> "StereoRig":
        """The default rig, conf/camera/default.yaml."""
        return cls.from_yaml(DEFAULT_CONFIG, **kw)

    def to_config(self) -> dict:
        """`{cameras: [explicit entry, explicit entry]}`, plain Python types."""
        return {"cameras": [c.to_config() for c in self.cameras]}

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """World points [..., 3] (m) -> u = (x1, y1, x2, y2) [..., 4] (px)."""
        return torch.cat([c.project(x) for c in self.cameras], -1)

    forward = project

    def visible(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] (m) -> [...] bool: in front of and inside the image of both cameras."""
        return self.cameras[0].visible(x) & self.cameras[1].visible(x)

    def image_jacobian(self, x: torch.Tensor) -> torch.Tensor:
        """J = d project / d x at one point x [3] (m) -> [4, 3] (px per m)."""
        x = self.cameras[0]._float(torch.as_tensor(x))
        if tuple(x.shape) != (3,):
            raise ValueError(f"x must have shape [3], got {list(x.shape)}")
        return torch.func.jacrev(self.project)(x)

    def mm_per_px(self, x: torch.Tensor | Sequence[float]) -> float:
        """Cartesian displacement per pixel of 4-D image displacement at x [3] (m), in mm:
        sqrt(3 / ||J||_F^2) = rms ||dx|| / rms ||J dx|| for isotropic small dx (paper Table III
        compares mm and pixel errors by this ratio)."""
        if not torch.is_tensor(x):
            x = torch.tensor(x, dtype=self.cameras[0].rx.dtype, device=self.cameras[0].rx.device)
        J = self.image_jacobian(x).detach()
        return 1000.0 * math.sqrt(3.0 / float((J * J).sum()))

    def frozen(self, dtype: torch.dtype | None = None, device=None) -> "FrozenRig":
        """This rig's projection with its parameters frozen into stacked tensors (see FrozenRig)."""
        p = self.cameras[0].rx
        return FrozenRig(self, dtype or p.dtype, device or p.device)

    def describe(self) -> str:
        """A few human-readable lines: each camera's eye (m), f, kappa1, image size; baseline."""
        lines = []
        eyes = []
        with torch.no_grad():
            for c in self.cameras:
                e = c.position().double().cpu()
                eyes.append(e)
                lines.append(f"camera '{c.name}': eye ({e[0]:+.3f}, {e[1]:+.3f}, {e[2]:+.3f}) m, "
                             f"f {float(c.f):.3f} mm, kappa1 {float(c.kappa1):.3g} 1/mm^2, "
                             f"{c.width}x{c.height} px")
        lines.append(f"baseline {float(torch.linalg.norm(eyes[0] - eyes[1])):.3f} m")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# the rig with its parameters frozen: the plant's fast path
# ---------------------------------------------------------------------------------------------
class FrozenRig:
    """The same projection as `StereoRig.project`, with both cameras' parameters frozen into
    stacked tensors so one call costs a few dozen small ops (the training loop calls it twice per
    step). Still differentiable in the points x; not in the camera parameters (use StereoRig for
    calibration). Rebuild with `rig.frozen()` after changing the rig's parameters."""

    def __init__(self, rig: "StereoRig", dtype: torch.dtype, device):
        with torch.no_grad():
            cams = list(rig.cameras)
            like = torch.empty(0, dtype=dtype, device=device)
            R = torch.stack([c.rotation(like) for c in cams])  # [2, 3, 3]
            self.M = R.transpose(1, 2).permute(1, 0, 2).reshape(3, 6)  # x @ M = (R1 x, R2 x)
            self.T = torch.cat([c.translation(like) for c in cams])  # [6] m
            self.f = torch.stack([c._p("f", like) for c in cams]).view(2, 1)  # [2, 1] mm
            self.kappa1 = torch.stack([c._p("kappa1", like) for c in cams])  # [2] 1/mm^2
            # Eq. (2) as u = xy_d * scale + centre, per image coordinate (x1, y1, x2, y2)
            self.scale = torch.stack([c._p("sx", like) / c.dx.to(like) if k == 0 else 1 / c.dy.to(like)
                                      for c in cams for k in (0, 1)])  # [4] px/mm
            self.centre = torch.stack([c._p(k, like) for c in cams for k in ("cx", "cy")])  # [4] px
            self.size = rig.image_size.to(like)  # [4] px
            self.one = torch.ones((), dtype=dtype, device=device)
            # the pixel map's numbers in one tensor, which a compiled graph reads as views (`_parts`):
            # one graph input instead of five (each input costs a compiled call ~3 us on a 2-core CPU)
            self._packed = torch.cat([self.f.flatten(), self.kappa1, self.scale, self.centre, self.one.view(1)])

    def _parts(self):
        """(f [2, 1], kappa1 [2], scale [4], centre [4], one []) of Eq. (2): the tensors, or under
        torch.compile the same values as views of `_packed`."""
        if not torch.compiler.is_compiling():
            return self.f, self.kappa1, self.scale, self.centre, self.one
        p = self._packed
        return p[0:2].view(2, 1), p[2:4], p[4:8], p[8:12], p[12]

    def camera_points(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] world m -> [..., 2, 3] in each camera's frame."""
        check_last_dim(x, 3, "x")
        M, T = (self.M, self.T) if x.dtype == self.M.dtype else (self.M.to(x), self.T.to(x))
        if torch.compiler.is_compiling():  # the products written out: inductor fuses them (x @ M + T
            # was an extern addmm, ~4 % of a compiled 10-seed sc step); this order gave addmm's bits
            x_m = x[..., 0:1] * M[0] + x[..., 1:2] * M[1] + x[..., 2:3] * M[2]
            return (x_m + T).unflatten(-1, (2, 3))
        return (x @ M + T).unflatten(-1, (2, 3))

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """World points [..., 3] (m) -> u = (x1, y1, x2, y2) [..., 4] (px)."""
        return self._pixels(self.camera_points(x))

    def _pixels(self, x_c: torch.Tensor) -> torch.Tensor:
        f, kappa1, scale, centre, one = self._parts()
        f, kappa1, scale, centre, one = ((f, kappa1, scale, centre, one) if x_c.dtype == f.dtype
                                         else (t.to(x_c) for t in (f, kappa1, scale, centre, one)))
        # pinhole, [..., 2, 2] mm; depth floored at 1 um so a point on or behind the image plane
        # (never `visible`) still projects to finite pixels instead of inf/NaN
        xy_u = f * x_c[..., :2] / x_c[..., 2:3].clamp_min(1e-6)
        a = kappa1 * xy_u.square().sum(-1)  # [..., 2]
        # invert Tsai's distortion as TsaiCamera.distort, from the closer start s = 1 / (1 + a):
        # its error is O(a^2), so FAST_NEWTON_STEPS reach the same root to rounding
        # (no Python numbers in these ops: each would cost a scalar-to-tensor copy, several times
        # the op itself at the plant's batch sizes)
        s = torch.reciprocal(a + one)
        for _ in range(FAST_NEWTON_STEPS):
            as2 = a * s * s
            s = s - (torch.addcmul(s, s, as2) - one) / torch.add(one, as2, alpha=3)  # s(1 + a s^2) - 1 over 1 + 3 a s^2
        return (xy_u * s.unsqueeze(-1)).flatten(-2) * scale + centre

    def visible(self, x: torch.Tensor) -> torch.Tensor:
        """[..., 3] (m) -> [...] bool: in front of and inside the image of both cameras."""
        x_c = self.camera_points(x)
        u = self._pixels(x_c)
        return (x_c[..., 2] > 0).all(-1) & ((u >= 0) & (u <= self.size.to(u))).all(-1)
