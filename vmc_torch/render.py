"""The rendered plant: the arm in a robot simulator, an LED on it, two cameras that see pixels.

Optional extra `[sim]` (pybullet). The URDF is loaded in pybullet (DIRECT mode, no display); an
LED, a small sphere, rides on a link `led` fixed at `led_offset` (m, in the end link's frame) from
the end link (`with_led` writes that URDF; the analytic twin loads the same file); each camera of
the rig is rendered by pybullet's CPU renderer (ER_TINY_RENDERER, no GPU) with view and projection
matrices built from the camera's own Tsai parameters, and the LED's pixel is measured from the
image: the centroid of its pixels in the segmentation mask (sub-pixel, plain numpy).

Distortion: pybullet renders a distortion-free pinhole. The rig's kappa1 is applied to the
measured centroid (`TsaiCamera.distort` of the pinhole sensor point), i.e. the image is not
warped, the measurement is. Pixel convention: pixel (col, row) covers [col, col + 1) x
[row, row + 1) in frame-buffer coordinates, as `TsaiCamera.visible`'s 0 <= x_f <= width, so a
pixel's centre is at col + 0.5.

Visibility (the occlusion contract): the LED counts as seen in an image only where its mask has at
least `min_fill` of the pixels an unoccluded sphere at its depth covers (pi r_px^2), touches no
image edge and lies in front of the camera. A look that is not seen in both images gives NaN
pixels and visible=False: callers skip or re-plan it, never use it as a number.

Renders are looped on the host, one configuration at a time, outside any learner's tensor step
(the plant's `look`); `RenderedPlant.renders` / `render_seconds` count them.
"""
from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .errors import ConfigError, DataError
from .learners import UnitPlant
from .plant import Plant
from .robot import Robot

__all__ = ["with_led", "LedScene", "RenderedPlant", "RenderedUnitPlant", "require_pybullet",
           "LED_LINK", "DEFAULTS", "non_finite_seeds", "restore_seeds"]

LED_LINK = "led"
# the rendered plant's options (conf/plant/rendered.yaml mirrors them)
DEFAULTS = dict(led_radius=0.01, min_fill=0.7, control="kinematic", gravity=9.81, position_gain=0.03,
                max_force=200.0, settle_steps=240)


def require_pybullet():
    """The pybullet module, or one ConfigError line saying how to get it."""
    try:
        import pybullet
    except ImportError:
        raise ConfigError("the rendered plant needs pybullet: pip install 'vmc_torch[sim]'") from None
    return pybullet


def with_led(urdf: str | Path, end_link: str, offset: Sequence[float], out_dir: str | Path) -> Path:
    """A copy of `urdf` in out_dir with a link `led` fixed at `offset` (m, end link frame) from
    `end_link`; mesh file names are made absolute (package:// and relative ones resolved against
    the URDF's folder) so the copy loads from anywhere. -> the copy's path."""
    src = Path(urdf)
    try:
        text = src.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read URDF {str(src)!r} ({err})") from None
    if len(offset) != 3 or not all(math.isfinite(float(v)) for v in offset):
        raise ConfigError(f"led_offset must be 3 finite numbers [x, y, z] (m), got {list(offset)}")
    if re.search(r'<link\s+name\s*=\s*"' + LED_LINK + '"', text):
        raise ConfigError(f"URDF {str(src)!r} already has a link named {LED_LINK!r}")
    if not re.search(r'<link\s+name\s*=\s*"' + re.escape(end_link) + '"', text):
        raise ConfigError(f"unknown end link {end_link!r} in {src}")
    base = src.resolve().parent

    def absolute(m):
        name = m.group(2)
        name = name[len("package://"):] if name.startswith("package://") else name
        p = Path(name)
        return f'{m.group(1)}"{p if p.is_absolute() else base / p}"'

    text = re.sub(r'(filename\s*=\s*)"([^"]*)"', absolute, text)
    x, y, z = (float(v) for v in offset)
    led = (f'  <link name="{LED_LINK}"/>\n'
           f'  <joint name="{LED_LINK}_joint" type="fixed">\n'
           f'    <parent link="{end_link}"/>\n    <child link="{LED_LINK}"/>\n'
           f'    <origin xyz="{x!r} {y!r} {z!r}" rpy="0 0 0"/>\n  </joint>\n')
    end = text.rfind("</robot>")
    if end < 0:
        raise ConfigError(f"malformed URDF {src}: no </robot>")
    out = Path(out_dir) / f"{src.stem}_led.urdf"
    out.write_text(text[:end] + led + text[end:])
    return out


_LED_URDFS: dict = {}  # (urdf, end_link, offset) -> (TemporaryDirectory, Path): one copy a process


def led_robot(robot_cfg, offset: Sequence[float]) -> dict:
    """The robot config whose end point is the LED: `robot_cfg` {urdf, end_link, learned_joints?}
    with urdf the copy `with_led` writes (kept for the process's life) and end_link `led`."""
    from .paths import resolve_urdf

    urdf = str(resolve_urdf(robot_cfg["urdf"]))
    end = robot_cfg.get("end_link", "tool")
    key = (urdf, end, tuple(float(v) for v in offset))
    if key not in _LED_URDFS:
        tmp = tempfile.TemporaryDirectory(prefix="vmc_led_")
        _LED_URDFS[key] = (tmp, with_led(urdf, end, offset, tmp.name))
    return {"urdf": str(_LED_URDFS[key][1]), "end_link": LED_LINK, "learned_joints": robot_cfg.get("learned_joints")}


def _view_matrix(cam) -> list:
    """pybullet's (OpenGL, column-major) view matrix of a Tsai camera: camera x right, y down,
    z forward (Tsai) -> OpenGL's x right, y up, looking along -z: diag(1, -1, -1) [R T]."""
    with torch.no_grad():
        R = cam.rotation().double().cpu().numpy()
        T = cam.translation().double().cpu().numpy()
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, T
    M = np.diag([1.0, -1.0, -1.0, 1.0]) @ M
    return M.T.reshape(-1).tolist()


def _focal_px(cam) -> tuple:
    """(fx, fy) px: sx f / dx, f / dy."""
    with torch.no_grad():
        return float(cam.sx * cam.f / cam.dx), float(cam.f / cam.dy)


def _projection_matrix(cam, near: float, far: float) -> list:
    """pybullet's (OpenGL, column-major) projection for the camera's pinhole: fx = sx f / dx,
    fy = f / dy (px), principal point (cx, cy) px, image width x height. From
    x_ndc = 2 x_f / W - 1, y_ndc = 1 - 2 y_f / H with x_f = fx X/Z + cx, y_f = fy Y/Z + cy."""
    W, H = cam.width, cam.height
    fx, fy = _focal_px(cam)
    # the tiny renderer samples output pixel (col, row) at window point (col, H - 1 - row), which
    # is x_f = col, y_f = row + 1 for the unshifted matrix: half a pixel moves it to the centre
    with torch.no_grad():
        cx, cy = float(cam.cx) - 0.5, float(cam.cy) + 0.5
    P = np.zeros((4, 4))
    P[0, 0], P[0, 2] = 2 * fx / W, 1 - 2 * cx / W
    P[1, 1], P[1, 2] = 2 * fy / H, 2 * cy / H - 1
    P[2, 2], P[2, 3] = -(far + near) / (far - near), -2 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.reshape(-1).tolist()


@contextlib.contextmanager
def _quiet():
    """The process's stdout file descriptor sent to /dev/null for the block (C-level prints)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


class LedScene:
    """One pybullet DIRECT world: the arm (URDF with the `led` link), the LED sphere, the rig.

    set_joints(values) puts the arm at the movable joints' values (chain order of `joint_names`,
    rad or m); kinematic by default, or under position control with gravity (control="position":
    the arm starts at the command and settles for settle_steps under its motors, so the achieved
    joints differ from the commanded by the controller's error). measure() renders both cameras
    and returns the LED's pixels."""

    def __init__(self, urdf: str | Path, joint_names: Sequence[str], rig, led_radius: float = 0.01,
                 min_fill: float = 0.7, control: str = "kinematic", gravity: float = 9.81,
                 position_gain: float = 0.03, max_force: float = 200.0, settle_steps: int = 240,
                 near: float = 0.05, far: float = 20.0):
        pb = require_pybullet()
        if not (led_radius > 0 and math.isfinite(led_radius)):
            raise ConfigError(f"led_radius must be a finite value > 0 m, got {led_radius}")
        if not 0 < min_fill <= 1:
            raise ConfigError(f"min_fill must be in (0, 1], got {min_fill}")
        if control not in ("kinematic", "position"):
            raise ConfigError(f"control {control!r} not supported. Available: kinematic, position")
        self.pb = pb
        with _quiet():  # pybullet prints its URDF importer's warnings on the C stdout
            self.client = pb.connect(pb.DIRECT)
            self._load(urdf, control)
        self.led_radius, self.min_fill, self.control = float(led_radius), float(min_fill), control
        self.position_gain, self.max_force, self.settle_steps = position_gain, max_force, int(settle_steps)
        c = self.client
        by_name, self.led_index = {}, None
        for j in range(pb.getNumJoints(self.arm, physicsClientId=c)):
            info = pb.getJointInfo(self.arm, j, physicsClientId=c)
            by_name[info[1].decode()] = j
            if info[12].decode() == LED_LINK:
                self.led_index = j
        if self.led_index is None:
            raise ConfigError(f"URDF {urdf} has no link {LED_LINK!r} (see render.with_led)")
        missing = [n for n in joint_names if n not in by_name]
        if missing:
            raise ConfigError(f"pybullet does not find joints {missing} in {urdf}")
        self.joints = [by_name[n] for n in joint_names]
        shape = pb.createVisualShape(pb.GEOM_SPHERE, radius=self.led_radius, rgbaColor=[0.1, 1.0, 0.1, 1.0],
                                     physicsClientId=c)
        self.led = pb.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, physicsClientId=c)
        pb.setGravity(0, 0, -float(gravity) if control == "position" else 0.0, physicsClientId=c)
        self.cameras = list(rig.cameras)
        self.views = [_view_matrix(cam) for cam in self.cameras]
        self.projections = [_projection_matrix(cam, near, far) for cam in self.cameras]
        self.renders, self.render_seconds = 0, 0.0

    def _load(self, urdf, control) -> None:
        pb = self.pb
        self.arm = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=self.client,
                               flags=pb.URDF_USE_INERTIA_FROM_FILE if control == "position" else 0)

    def close(self) -> None:
        if self.client is not None and self.pb.isConnected(self.client):
            self.pb.disconnect(self.client)
        self.client = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # -- the arm --------------------------------------------------------------------------------
    def set_joints(self, values: Sequence[float]) -> np.ndarray:
        """Command the movable joints (chain order) -> the achieved values [n] (== command when
        kinematic)."""
        pb, c = self.pb, self.client
        for j, v in zip(self.joints, values):
            pb.resetJointState(self.arm, j, float(v), 0.0, physicsClientId=c)
        if self.control == "position":
            pb.setJointMotorControlArray(self.arm, self.joints, pb.POSITION_CONTROL, targetPositions=list(values),
                                         positionGains=[self.position_gain] * len(self.joints),
                                         forces=[self.max_force] * len(self.joints), physicsClientId=c)
            for _ in range(self.settle_steps):  # simulated time, not a batch axis
                pb.stepSimulation(physicsClientId=c)
            return np.array([s[0] for s in pb.getJointStates(self.arm, self.joints, physicsClientId=c)])
        return np.asarray(values, dtype=np.float64)

    def led_position(self) -> np.ndarray:
        """The `led` link's origin in the world, from pybullet's own link state [3] m; the LED
        sphere is moved there."""
        pb, c = self.pb, self.client
        pos = pb.getLinkState(self.arm, self.led_index, computeForwardKinematics=True, physicsClientId=c)[4]
        pb.resetBasePositionAndOrientation(self.led, pos, [0, 0, 0, 1], physicsClientId=c)
        return np.asarray(pos, dtype=np.float64)

    # -- the cameras ----------------------------------------------------------------------------
    def render(self, k: int, links: bool = False):
        """Camera k's image: (rgb [H, W, 3] uint8, segmentation [H, W] int: body id per pixel;
        links: pybullet's body + ((link index + 1) << 24) per pixel instead, -1 where nothing)."""
        pb, cam = self.pb, self.cameras[k]
        flags = pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX if links else 0
        t0 = time.perf_counter()
        _, _, rgb, _, seg = pb.getCameraImage(cam.width, cam.height, self.views[k], self.projections[k],
                                              renderer=pb.ER_TINY_RENDERER, flags=flags,
                                              physicsClientId=self.client)
        self.render_seconds += time.perf_counter() - t0
        self.renders += 1
        rgb = np.asarray(rgb, dtype=np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
        return rgb, np.asarray(seg).reshape(cam.height, cam.width)

    def centroid(self, k: int, seg: np.ndarray, x_led: np.ndarray):
        """The LED's pixel in camera k from its mask: -> (x_f, y_f) px with kappa1 applied, seen.

        Seen: at least min_fill of pi r_px^2 pixels (r_px from the LED's depth in pybullet's
        world and the pinhole focal length), not touching an image edge, in front."""
        cam = self.cameras[k]
        rows, cols = np.nonzero(seg == self.led)
        with torch.no_grad():
            z = float(cam.world_to_camera(torch.as_tensor(x_led, dtype=torch.float64))[2])
        if z <= 0 or rows.size == 0:
            return (math.nan, math.nan), False
        fx, fy = _focal_px(cam)
        expected = math.pi * (fx * self.led_radius / z) * (fy * self.led_radius / z)
        edge = rows.min() == 0 or cols.min() == 0 or rows.max() == cam.height - 1 or cols.max() == cam.width - 1
        seen = rows.size >= self.min_fill * expected and not edge
        if not seen:
            return (math.nan, math.nan), False
        pin = torch.tensor([cols.mean() + 0.5, rows.mean() + 0.5], dtype=torch.float64)  # pinhole px
        with torch.no_grad():  # Tsai's kappa1 applied to the measurement (no distortion in the render)
            uv = cam.sensor_to_pixel(cam.distort(cam.pixel_to_sensor(pin)))
        return (float(uv[0]), float(uv[1])), True

    def measure(self, keep_images: bool = False):
        """Render both cameras -> (u [4] px (x1, y1, x2, y2), NaN where unseen; x [3] m; seen
        [2] bool; images (rgb per camera) if keep_images)."""
        x = self.led_position()
        u, seen, images = [], [], []
        for k in range(len(self.cameras)):
            rgb, seg = self.render(k)
            uv, ok = self.centroid(k, seg, x)
            u.extend(uv)
            seen.append(ok)
            if keep_images:
                images.append(rgb)
        return np.asarray(u), x, np.asarray(seen), images


class RenderedPlant:
    """The plant rendered: the analytic twin `model` (a Plant whose end link is the LED) gives the
    limits, box, rig, normaliser and the sampler's joint draws; pybullet gives where the LED is and
    what the cameras see. The Plant API for the questions a plant answers, any leading shape:

        look(theta [..., n] rad) -> (u [..., 4] px, NaN where unseen; x [..., 3] m; visible [...])
        position(theta) -> [..., 3] m (pybullet's link state);  image(theta) -> [..., 4] px
        sample_workspace(n, generator) -> theta, x, u of configurations that are in the box and seen
    """

    def __init__(self, model: Plant, scene: LedScene):
        self.model, self.scene = model, scene
        self.robot, self.rig, self.view = model.robot, model.rig, model.view
        self.box_lo, self.box_hi, self.noise, self.normaliser = model.box_lo, model.box_hi, model.noise, model.normaliser
        self.looks = 0  # configurations rendered (two images each)
        self.unseen = 0  # of which the LED was not seen in both images

    @classmethod
    def build(cls, robot_cfg, camera_cfg, plant_cfg, render_cfg=None, device="cpu", dtype=torch.float32,
              led_offset: Optional[Sequence[float]] = None) -> "RenderedPlant":
        """From plain mappings: robot {urdf, end_link, learned_joints?}, camera {cameras}, plant
        {box_lo?, box_hi?} and render (DEFAULTS' keys). led_offset (m, end link frame): the LED's
        place; None: robot_cfg's `led_offset`, else (0, 0, 0)."""
        render_cfg = {**DEFAULTS, **dict(render_cfg or {})}
        unknown = set(render_cfg) - set(DEFAULTS)
        if unknown:
            raise ConfigError(f"unknown rendered-plant options {sorted(unknown)}. Available: {', '.join(DEFAULTS)}")
        if led_offset is None:
            led_offset = robot_cfg.get("led_offset") or dict(plant_cfg).get("led_offset") or (0.0, 0.0, 0.0)
        twin = led_robot(robot_cfg, led_offset)
        plant_cfg = {k: v for k, v in dict(plant_cfg).items() if k in ("box_lo", "box_hi")}  # the images are the sensor
        model = Plant.from_config(twin, camera_cfg, plant_cfg, device=device, dtype=dtype)
        scene = LedScene(twin["urdf"], model.robot.joint_names, model.rig, **render_cfg)
        out = cls(model, scene)
        out.led_offset = [float(v) for v in led_offset]
        return out

    # -- what the Plant API passes through ------------------------------------------------------
    lower = property(lambda self: self.model.lower)
    upper = property(lambda self: self.model.upper)
    n_joints = property(lambda self: self.model.n_joints)
    device = property(lambda self: self.model.device)
    dtype = property(lambda self: self.model.dtype)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """The analytic twin's projection (for turning Cartesian paths into image targets)."""
        return self.model.project(x)

    def in_box(self, x):
        return self.model.in_box(x)

    def triangulate(self, u, iters: int = 10):
        return self.model.triangulate(u, iters)

    def sample_joints(self, n, generator=None):
        return self.model.sample_joints(n, generator)

    def add_noise(self, u, generator=None):
        return u  # the images are the sensor: no extra noise

    # -- rendering ------------------------------------------------------------------------------
    @property
    def renders_per_second(self) -> float:
        return self.scene.renders / self.scene.render_seconds if self.scene.render_seconds > 0 else float("nan")

    @property
    def unseen_share(self) -> float:
        return self.unseen / self.looks if self.looks else 0.0

    def look(self, theta: torch.Tensor, keep_images: bool = False):
        """Move the arm to each configuration theta [..., n] rad in turn and look (host loop over
        the batch): -> u [..., 4] px (NaN where the LED is not seen in both images), x [..., 3] m
        (pybullet's LED position, the achieved joints'), visible [...] bool; with keep_images, also
        a list of (rgb left, rgb right) per configuration."""
        lead = theta.shape[:-1]
        full = self.robot.full_angles(theta.detach().to(torch.float64)).reshape(-1, len(self.robot.joint_names)).cpu().numpy()
        if not keep_images:  # a configuration asked for twice in one batch (padding rows) renders once
            full, inverse = np.unique(full, axis=0, return_inverse=True)
        u = np.empty((full.shape[0], 4))
        x = np.empty((full.shape[0], 3))
        vis = np.empty(full.shape[0], dtype=bool)
        images = []
        for i, q in enumerate(full):  # renders: one configuration at a time, on the host
            if not np.isfinite(q).all():  # a command computed from an unseen look: no move, no number
                u[i], x[i], vis[i] = np.nan, np.nan, False
                images.append([])
                continue
            self.scene.set_joints(q)
            u[i], x[i], seen, ims = self.scene.measure(keep_images)
            vis[i] = bool(seen.all())
            if not vis[i]:
                u[i] = np.nan
            images.append(ims)
        self.looks += full.shape[0]
        self.unseen += int((~vis).sum())
        if not keep_images:
            inverse = inverse.reshape(-1)
            u, x, vis = u[inverse], x[inverse], vis[inverse]
        like = dict(device=theta.device, dtype=theta.dtype)
        out = (torch.as_tensor(u, **like).reshape(*lead, 4), torch.as_tensor(x, **like).reshape(*lead, 3),
               torch.as_tensor(vis, device=theta.device).reshape(lead))
        return out + (images,) if keep_images else out

    def position(self, theta: torch.Tensor) -> torch.Tensor:
        """[..., n] rad -> [..., 3] m from pybullet's link state (no render)."""
        lead = theta.shape[:-1]
        full = self.robot.full_angles(theta.detach().to(torch.float64)).reshape(-1, len(self.robot.joint_names)).cpu().numpy()
        x = np.empty((full.shape[0], 3))
        for i, q in enumerate(full):
            if not np.isfinite(q).all():
                x[i] = np.nan
                continue
            self.scene.set_joints(q)
            x[i] = self.scene.led_position()
        return torch.as_tensor(x, device=theta.device, dtype=theta.dtype).reshape(*lead, 3)

    def image(self, theta: torch.Tensor) -> torch.Tensor:
        return self.look(theta)[0]

    def observe(self, theta: torch.Tensor, generator=None) -> torch.Tensor:
        return self.look(theta)[0]

    def sample_workspace(self, n: int, generator: Optional[torch.Generator] = None, chunk: int = 1 << 18):
        """n configurations in the box (analytic twin's draws and box test) whose LED is seen in
        both rendered images: theta [n, n_joints] rad, x [n, 3] m (pybullet), u [n, 4] px
        (measured). Draws that are not seen are skipped (counted in `unseen`)."""
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ConfigError(f"sample_workspace needs n >= 1 samples, got {n}")
        kept, need = [], int(n)
        tries = 0
        while need > 0:  # rendered in small batches: each kept one cost two renders
            theta, _ = self.model.sample_where(need + need // 4 + 4, self.model.valid, generator, chunk,
                                               "lands in the box and both images", "sample_workspace")
            u, x, vis = self.look(theta)
            kept.append((theta[vis], x[vis], u[vis]))
            need -= int(vis.sum())
            tries += 1
            if tries > 50 and sum(k[0].shape[0] for k in kept) == 0:
                raise ConfigError("sample_workspace: the LED is never seen in both rendered images; "
                                  "check led_offset and led_radius")
        theta, x, u = (torch.cat([k[i] for k in kept])[:int(n)] for i in range(3))
        return theta, x, u

    def describe(self) -> str:
        s = self.scene
        return (self.model.describe() + f"\nrendered: pybullet ER_TINY_RENDERER, LED radius {s.led_radius * 1000:g} mm "
                f"at {self.led_offset} m from the end link, min_fill {s.min_fill}, control {s.control}")


class RenderedUnitPlant(UnitPlant):
    """vmc_torch.learners.UnitPlant over a RenderedPlant: observe renders.

    A look whose LED is not seen in both images must not become a result. The learners' tensor
    steps cannot branch on it (and a NaN would break their SVDs), so the look returns a stand-in
    (the analytic twin's pixels of pybullet's LED position) and is *counted*: after `track(lead)`,
    `unseen_looks` [lead] long counts, per batch row (e.g. [S, T] seeds x targets), the unseen
    looks that touched it and `tainted` [lead] bool marks the rows it is > 0 for: a look of that
    leading shape counts for its own rows; a 2-D look [K, n] (a probe of some rows: its rows lie
    within a probe step of rows looked at before) for the rows it comes from; any other look that
    is unseen for every row. The caller drops (evaluation, a path's points), undoes (training,
    online learning) or replaces by its own estimate (vmc_torch.tracking) what an unseen look
    touched."""

    def __init__(self, plant: RenderedPlant, limiter: bool = True, normaliser=None, stand_in: bool = True):
        super().__init__(plant, limiter=limiter, generator=None, normaliser=normaliser)
        self.stand_in = stand_in  # False: an unseen look gives NaN pixels (training: a NaN state is undone)
        self.unseen_looks: Optional[torch.Tensor] = None
        self._lead: tuple = ()
        self._recent: list = []
        self._probes = True

    @property
    def tainted(self) -> Optional[torch.Tensor]:
        """[lead] bool: the rows an unseen look touched since track() (None before it)."""
        return None if self.unseen_looks is None else self.unseen_looks > 0

    def without_stream(self) -> "RenderedUnitPlant":
        return self

    def track(self, lead: Sequence[int], probes: bool = True) -> None:
        """Start counting unseen looks per row of leading shape `lead` (from zero); probes=False:
        a 2-D look of another shape is not read as a probe (a training step's looks at bank rows)."""
        self._lead = tuple(int(v) for v in lead)
        self._probes = bool(probes)
        self._recent = []
        self.unseen_looks = torch.zeros(self._lead, dtype=torch.long, device=self.plant.device)

    def observe(self, theta_unit: torch.Tensor):
        """Move and look: theta_unit [..., n] -> (u_unit [..., 4], x [..., 3] m); unseen looks
        give the stand-in and are counted (see the class docstring)."""
        u, x, seen = self.plant.look(self.norm.theta_from_unit(theta_unit))
        hidden = ~seen
        if self.stand_in and bool(hidden.any()):  # (host sync: the rendered plant's loop runs on the host anyway)
            with torch.no_grad():
                stand_in = self.plant.model.project(x.to(self.plant.dtype)).to(u)
            u = torch.where(hidden.unsqueeze(-1), stand_in, u)
        if self.unseen_looks is not None:
            self._mark(theta_unit, hidden)
        return self.norm.u_to_unit(u), x

    def _mark(self, theta_unit: torch.Tensor, hidden: torch.Tensor) -> None:
        lead, n = tuple(theta_unit.shape[:-1]), theta_unit.shape[-1]
        flat = self.unseen_looks.view(-1)
        if lead == self._lead:
            flat += hidden.reshape(-1).to(flat.device)
            self._recent = (self._recent + [theta_unit.detach().reshape(-1, n)])[-3:]
        elif self._probes and theta_unit.dim() == 2 and self._recent:
            if bool(hidden.any()):
                rows = theta_unit.detach()[hidden]  # [h, n]
                recent = torch.stack(self._recent)  # [r, B, n]
                d = (rows[:, None, None, :] - recent[None]).abs().amax(-1).amin(1)  # [h, B]
                flat.index_add_(0, d.argmin(-1).to(flat.device), torch.ones_like(d[:, 0], dtype=flat.dtype))
        elif bool(hidden.any()):
            flat += 1


# ---------------------------------------------------------------------------------------------
# the arms of the independent check, and the check itself
# ---------------------------------------------------------------------------------------------
# robot configs; the LED 3 cm beyond the PowerCube's tool (its 1.5 cm tool sphere would hide it),
# 7 cm beyond the iiwa's link 7 origin (inside the flange mesh at 0), 3 cm beyond the Panda's grasp
# target (between the fingers)
ARMS = {"powercube": {"urdf": "powercube.urdf", "end_link": "tool", "led_offset": [0.0, 0.0, 0.03]},
        "iiwa": {"urdf": "pybullet_data:kuka_iiwa/model.urdf", "end_link": "lbr_iiwa_link_7",
                 "led_offset": [0.0, 0.0, 0.07]},
        "panda": {"urdf": "pybullet_data:franka_panda/panda.urdf", "end_link": "panda_grasptarget",
                  "led_offset": [0.0, 0.0, 0.03]}}


def arm_config(name: str) -> dict:
    """The robot config of one of ARMS, with `pybullet_data:` resolved to the wheel's folder."""
    if name not in ARMS:
        raise ConfigError(f"arm {name!r} not supported. Available: {', '.join(ARMS)}")
    cfg = dict(ARMS[name])
    if cfg["urdf"].startswith("pybullet_data:"):
        require_pybullet()
        import pybullet_data

        cfg["urdf"] = str(Path(pybullet_data.getDataPath()) / cfg["urdf"].split(":", 1)[1])
    return cfg


def check_against_model(plant: RenderedPlant, n: int, generator: Optional[torch.Generator] = None) -> dict:
    """The world model checked against the simulator: random configurations in the box that the
    analytic twin sees are drawn until n of them have their rendered LED seen in both images too
    (occlusion by the arm: the others are counted, not compared); for those n, the measured
    centroid against vmc_torch's FK + Tsai projection of the same point. -> {"drawn": draws up to
    the n-th seen one, "seen": n, "px": [n] 4-D norm (px), "px_image": [n, 2] per camera (px),
    "mm": [n] pybullet's LED position vs vmc_torch's FK (mm)} (tensors float64)."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ConfigError(f"check_against_model needs n >= 1 configurations, got {n}")
    parts, drawn, need, tries = [], 0, int(n), 0
    while need > 0:  # rendered in batches; the draws after the n-th seen one are not counted
        theta, _ = plant.model.sample_where(need + need // 4 + 4, plant.model.valid, generator,
                                            what="lands in the box and both images", caller="check_against_model")
        theta = theta.to(torch.float64)
        u, x, seen = plant.look(theta)
        upto = int(torch.searchsorted(seen.cumsum(0), torch.tensor(need))) + 1 if int(seen.sum()) >= need else len(seen)
        drawn += upto
        keep = seen.clone()
        keep[upto:] = False
        parts.append((theta[keep], u[keep], x[keep]))
        need -= int(keep.sum())
        tries += 1
        if tries > 50 and need == n:
            raise ConfigError("check_against_model: the LED is never seen in both rendered images; "
                              "check led_offset and led_radius")
    theta, u, x = (torch.cat([q[i] for q in parts]) for i in range(3))
    with torch.no_grad():
        x_model = plant.model.robot.position(theta.to(plant.dtype)).to(torch.float64)
        u_model = plant.model.rig.project(x_model.to(plant.dtype)).to(torch.float64)
    d = u.to(torch.float64) - u_model
    return {"drawn": drawn, "seen": int(theta.shape[0]), "px": d.norm(dim=-1),
            "px_image": torch.stack([d[:, :2].norm(dim=-1), d[:, 2:].norm(dim=-1)], -1),
            "mm": 1000 * (x.to(torch.float64) - x_model).norm(dim=-1)}


# ---------------------------------------------------------------------------------------------
# training and isolated targets on the rendered plant (occlusion: skipped, never a number)
# ---------------------------------------------------------------------------------------------
def renders_per_second(plant: RenderedPlant, n: int = 8, generator: Optional[torch.Generator] = None) -> float:
    """Measured on n random configurations of the box (2 renders each), for cost estimates."""
    theta = plant.model.sample_where(n, plant.model.valid, generator or torch.Generator().manual_seed(0))[0]
    renders, seconds = plant.scene.renders, plant.scene.render_seconds
    plant.look(theta)
    return (plant.scene.renders - renders) / max(plant.scene.render_seconds - seconds, 1e-9)


def non_finite_seeds(state: dict, S: int) -> torch.Tensor:
    """[S] bool: the seeds whose state holds a non-finite value."""
    bad = torch.zeros(S, dtype=torch.bool, device=next(iter(state.values())).device)
    for v in state.values():
        if v.is_floating_point():
            bad |= ~torch.isfinite(v.reshape(S, -1)).all(dim=1)
    return bad


def restore_seeds(state: dict, before: dict, bad: torch.Tensor) -> None:
    """Put back, in place, the state of the seeds `bad` [S] bool from `before` (a step or an online
    update that used an unseen look is undone; the learner's state_changed() then drops caches).
    A bank that grew in the step keeps its new rows zero for them (their counts are restored, so
    those rows are outside the mask)."""
    for k, v in state.items():
        old = before[k]
        if v.shape == old.shape:
            v[bad] = old[bad]
        else:
            region = (bad,) + tuple(slice(0, d) for d in old.shape[1:])
            v[bad] = 0
            v[region] = old[bad]


def train_rendered(plant: RenderedPlant, model, seeds: Sequence[int], n_train: int, progress: bool = False):
    """pipeline.train's work on the rendered plant, eagerly (pybullet renders inside each look):
    each seed's training data are configurations whose LED is seen (unseen draws skipped); a step
    that used an unseen look (NaN pixels that reached its seed's state) is undone for that seed
    and counted.
    Random streams as pipeline's (generator 4 s + k). -> (pipeline.Trained, {"skipped_steps": [S],
    "skipped_step_share", "renders", "render_seconds", "renders_per_second", ...})."""
    from .learners import build_learner
    from .pipeline import Trained, draw_streams, make_training_data, model_options, seed_generators

    seeds = list(seeds)
    name, options = model_options(model)
    learner = build_learner(name, len(seeds), n_train, plant.n_joints, plant.device, plant.dtype, **options)
    learner.init_state(seed_generators(seeds, plant.device, 0))
    if learner.model_based:
        learner.set_model(plant.model)
        learner.fit()
        return Trained(learner, plant, 0.0, 0.0), {}
    t0 = time.perf_counter()
    looks0, unseen0 = plant.looks, plant.unseen
    theta, x, u = make_training_data(plant, seeds, n_train)  # rendered: the LED's measured pixels
    data_seconds = time.perf_counter() - t0
    data_unseen = (plant.unseen - unseen0) / max(plant.looks - looks0, 1)
    norm = plant.normaliser
    u_unit, theta_unit = norm.u_to_unit(u), norm.theta_to_unit(theta)
    # an unseen look gives NaN: a step whose state it reaches is undone for that seed (a step's looks
    # at padded bank rows it then drops never count)
    uplant = RenderedUnitPlant(plant, limiter=learner.limiter, stand_in=False)
    streams = draw_streams(learner, seeds, n_train)
    S = len(seeds)
    skipped = torch.zeros(S, dtype=torch.long)
    moves = torch.zeros(S, dtype=torch.float64)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_train, desc=f"train {name} x{S} (rendered)", unit="step", mininterval=1.0)
    t0 = time.perf_counter()
    for t in range(n_train):  # the host loop of a rendered plant: one step, then its check
        before = {k: v.clone() for k, v in learner.state.items()}
        out = learner.train_step(t, u_unit[:, t], theta_unit[:, t], uplant, **{k: v[:, t] for k, v in streams.items()})
        bad = non_finite_seeds(learner.state, S)
        if bool(bad.any()):  # (host sync: the rendered plant's loop runs on the host anyway)
            restore_seeds(learner.state, before, bad)
            learner.state_changed()
        skipped += bad.cpu().long()
        if "robot_moves" in out:
            moves += out["robot_moves"].detach().cpu().to(torch.float64)
        if bar is not None:
            bar.update(1)
    train_seconds = time.perf_counter() - t0
    if bar is not None:
        bar.close()
    learner.robot_moves_per_sample = (moves / max(n_train, 1)).to(device=plant.device, dtype=plant.dtype)
    learner.compiled, learner.compile_seconds = False, 0.0
    learner.compact()
    info = {"skipped_steps": skipped.tolist(), "skipped_step_share": float(skipped.sum()) / (S * n_train),
            "data_unseen_share": data_unseen,
            "renders": plant.scene.renders, "render_seconds": plant.scene.render_seconds,
            "renders_per_second": plant.renders_per_second}
    return Trained(learner, plant, data_seconds, train_seconds), info


def evaluate_isolated_rendered(learner, plant: RenderedPlant, n_test: int, criteria, fine_steps: int,
                               seed: int = 12345, chunk: int = 8192, limiter: Optional[bool] = None,
                               normaliser=None):
    """§5.3.1 on the rendered plant: targets are the LED's measured pixels at n_test random
    configurations where it is seen (x: pybullet's LED position); the lazy arm's current pose an
    independent draw of the analytic twin. Every look renders; a target any of whose looks (any
    seed, any step, probes included: RenderedUnitPlant.tainted) was unseen is dropped for that
    criterion, never averaged.
    -> ({criterion: reach_errors dict over the kept targets}, occlusion info)."""
    from .metrics import TARGET_DIM, concat_targets, reach_errors

    g = torch.Generator(device=plant.device).manual_seed(seed)
    looks0, unseen0 = plant.looks, plant.unseen
    _, x, u = plant.sample_workspace(n_test, g)
    drawn_unseen = (plant.unseen - unseen0) / max(plant.looks - looks0, 1)
    theta_c, _, _ = plant.model.sample_workspace(n_test, g)
    targets = {"x": x, "u": u, "theta_current": theta_c}
    uplant = RenderedUnitPlant(plant, limiter=learner.limiter if limiter is None else limiter, normaliser=normaliser)
    looks1, unseen1 = plant.looks, plant.unseen
    norm, S, T = uplant.norm, learner.n_seeds, n_test
    u_half = norm.u_half.to(plant.dtype)
    step = max(1, chunk // S)
    kept, lost = {}, {}
    for c in criteria:  # tasks.run_isolated's loop, each chunk's reach tracked for unseen looks
        parts, tainted = [], []
        for a in range(0, T, step):
            x_c, u_px = targets["x"][a:a + step], targets["u"][a:a + step]
            u_c = norm.u_to_unit(u_px).expand(S, -1, -1)
            tc = norm.theta_to_unit(targets["theta_current"][a:a + step]).expand(S, -1, -1)
            uplant.track(u_c.shape[:-1])
            parts.append(reach_errors(learner.reach(u_c, uplant, c, tc, fine_steps), x_c, u_px, u_half))
            tainted.append(uplant.tainted.clone())
        e = concat_targets(parts)
        ok = ~torch.cat(tainted, dim=1).any(dim=0)  # [T]: no seed's reach saw an unseen look
        index = ok.nonzero().squeeze(-1)
        if index.numel() == 0:
            raise DataError(f"rendered plant: every one of the {T} targets had a look whose LED was not seen "
                            f"(criterion {c}); the network's moves leave the images (train it longer?)")
        name = c if isinstance(c, str) else getattr(c, "__name__", "custom")
        kept[name] = {k: v.index_select(TARGET_DIM[k], index.to(v.device)) for k, v in e.items()}
        lost[name] = 1.0 - index.numel() / T
    info = {"target_draws_unseen_share": drawn_unseen, "targets_lost_share": lost,
            "reach_looks_unseen_share": (plant.unseen - unseen1) / max(plant.looks - looks1, 1),
            "n_test": n_test, "renders": plant.scene.renders, "renders_per_second": plant.renders_per_second,
            "led_offset_m": plant.led_offset, "led_radius_m": plant.scene.led_radius,
            "control": plant.scene.control}
    return kept, info


def deploy_plant(config, render_cfg=None, device="cpu", dtype=torch.float32) -> RenderedPlant:
    """deploy=rendered: the rendered plant of a checkpoint's run config (plain mappings: robot,
    camera, plant), whose end point must be an LED (plant.led_offset); render_cfg: DEFAULTS' keys."""
    plant_cfg = dict(config.get("plant") or {})
    if plant_cfg.get("led_offset") is None:
        raise ConfigError("deploy=rendered needs a checkpoint whose end point is an LED: train it with "
                          "plant.led_offset=[x,y,z] (m, end link frame; e.g. [0,0,0.03] for the PowerCube)")
    return RenderedPlant.build(config["robot"], config["camera"], plant_cfg, render_cfg, device=device, dtype=dtype,
                               led_offset=plant_cfg["led_offset"])


def train_on_rendered(robot_cfg, camera_cfg, plant_cfg, model, seeds: Sequence[int], n_train: int, n_test: int,
                      n_looks_per_test: int, device="cpu", dtype=torch.float32, progress: bool = False):
    """`python -m vmc_torch.train plant=rendered`'s work: the rendered plant, its cost in renders
    and seconds printed before training starts (an estimate: looks per step differ by learner),
    then train_rendered. n_looks_per_test: looks per isolated target
    of the evaluation that follows (criteria x (1 + fine steps)).
    -> (RenderedPlant, pipeline.Trained, info dict for results.json)."""
    import sys

    plant = RenderedPlant.build(robot_cfg, camera_cfg, plant_cfg, plant_cfg.get("render"), device=device, dtype=dtype)
    rate = renders_per_second(plant)
    S = len(seeds)
    per_step = 4 if model.get("name") == "sc" else 2  # looks a step makes (sc: two moves, re-observed centres)
    looks = {"data": int(S * n_train * 1.1), "steps": per_step * S * n_train,
             "evaluation": n_test * (2 + S * n_looks_per_test)}
    renders = 2 * sum(looks.values())
    print(f"plant=rendered: about {renders:,} renders ({', '.join(f'{k} {2 * v:,}' for k, v in looks.items())}) "
          f"at {rate:.0f} renders/s measured here: about {renders / rate:,.0f} s before anything else",
          file=sys.stderr, flush=True)
    run, info = train_rendered(plant, model, seeds, n_train, progress=progress)
    info["estimated_renders"] = renders
    return plant, run, info



def calibration_detections(plant: RenderedPlant, n: int, generator: Optional[torch.Generator] = None):
    """Calibration points from rendered images: the arm carries its LED to random configurations
    the analytic rig sees (anywhere, not only in the box, as calibration.make_calibration_data),
    both cameras are rendered, and the n whose LED is seen in both are kept. -> xw [n, 3] m (the
    LED's position from pybullet's link state: an exact external measurement), uv [2, n, 2] px (the
    measured centroids, camera k in uv[k]), float64."""
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ConfigError(f"calibration_detections needs n >= 1 points, got {n}")
    xs, us, need = [], [], int(n)
    while need > 0:  # rendered in batches: unseen draws skipped
        theta, _ = plant.model.sample_where(need + need // 4 + 4, plant.model.rig.visible, generator,
                                            what="puts the LED in both images", caller="calibration_detections")
        u, x, seen = plant.look(theta.to(torch.float64))
        xs.append(x[seen].to(torch.float64))
        us.append(u[seen].to(torch.float64))
        need -= int(seen.sum())
    xw, u = torch.cat(xs)[:int(n)], torch.cat(us)[:int(n)]
    return xw, torch.stack([u[:, :2], u[:, 2:]])
