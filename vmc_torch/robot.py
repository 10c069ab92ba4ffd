"""The arm: a URDF loaded through pytorch-kinematics, plus a fused forward kinematics.

`Robot.from_urdf` builds a `pytorch_kinematics.SerialChain` (the reference model) and, once, a
fused tip-to-base kinematics for the *learned* joints: every other joint (fixed, or movable but
held at a constant value) is folded into the static transforms, and every learned joint axis is
turned into the local z axis by a change of basis, so a joint step is

    p <- A_static (Rz(theta) p)      (revolute)        p <- A_static (p + theta e_z)   (prismatic)

on a 3-vector, i.e. one small matmul plus two multiply-adds per joint for the whole batch.

Shapes: theta [..., n_learned] rad (m for prismatic joints), positions [..., 3] m,
Jacobians [..., 3, n_learned]. Any leading batch shape, float32/float64, any device.
"""
from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import logging
import math
import re
import sys
from pathlib import Path
from typing import Mapping, Sequence

import torch
import pytorch_kinematics as pk

from vmc_torch.errors import RobotError, check_last_dim
from vmc_torch.linalg import batch_inner, written_out

__all__ = ["Robot"]

_PAPER_N_JOINTS = 7  # the PowerCube: joint 7 is held (position does not depend on it, Eq. (1))


@dataclasses.dataclass(frozen=True)
class _Tensors:
    """All tensors a Robot owns; moved as a whole by `Robot.to`.

    `W`, `b`, `tip` are the fused kinematics in float64 (cast per call to the input dtype);
    `W_c`, `b_c`, `tip_c` are the same cast to the robot's dtype (the common case, no cast).
    Step j (learned joint j, tip to base) maps a row vector p [B, 3] to
        Y = p @ W[j] + b[j]                       [B, 9]
        p' = cos(th_j) Y[:, 0:3] + sin(th_j) Y[:, 3:6] + Y[:, 6:9]     (revolute)
        p' = Y[:, 6:9] + th_j Y[:, 0:3]   (prismatic: W[j, :, 0:3] = 0, b[j, 0:3] = axis)
    """
    lower: torch.Tensor       # [n_learned] rad
    upper: torch.Tensor       # [n_learned] rad
    held: torch.Tensor        # [n_joints - n_learned] held joint values, chain order
    perm: torch.Tensor        # [n_joints] long: full = cat(learned, held)[..., perm]
    W: torch.Tensor           # [n_learned, 3, 9] float64
    b: torch.Tensor           # [n_learned, 9] float64
    tip: torch.Tensor         # [3] float64: tip position in the frame after the last learned joint
    W_c: torch.Tensor         # [n_learned, 3, 9] robot dtype
    b_c: torch.Tensor         # [n_learned, 9] robot dtype
    tip_c: torch.Tensor       # [3] robot dtype

    _FLOAT = ("lower", "upper", "held", "W_c", "b_c", "tip_c")  # follow the robot dtype

    def to(self, device=None, dtype=None) -> "_Tensors":
        out = {}
        for f in dataclasses.fields(self):
            t = getattr(self, f.name)
            out[f.name] = t.to(device=device, dtype=dtype if f.name in self._FLOAT else None)
        return _Tensors(**out)


_UNKNOWN = re.compile(r'Unknown (tag|attribute) "([^"]+)"')
log = logging.getLogger(__name__)


@contextlib.contextmanager
def _parser_messages(path):
    """Catch what the URDF parser writes to stderr while loading `path`: its "Unknown tag" and
    "Unknown attribute" lines (tags pytorch-kinematics does not model, e.g. Gazebo or MoveIt ones)
    become one logged warning naming them; any other line is passed on as it was."""
    caught = io.StringIO()
    try:
        with contextlib.redirect_stderr(caught):
            yield
    finally:
        unknown, other = {}, []
        for line in caught.getvalue().splitlines():
            m = _UNKNOWN.search(line)
            if m:
                unknown[m.group(2)] = unknown.get(m.group(2), 0) + 1
            elif line.strip():
                other.append(line)
        if other:
            sys.stderr.write("\n".join(other) + "\n")
        if unknown:
            names = ", ".join(f"{k} x{n}" if n > 1 else k for k, n in sorted(unknown.items()))
            log.warning("URDF %s: %d elements the parser does not model, ignored (%s)",
                        path.name, sum(unknown.values()), names)


def _one_line(e: BaseException) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())


def _axis_frame(axis: torch.Tensor) -> torch.Tensor:
    """[3, 3] float64 rotation Q with Q e_z = axis (identity when the axis already is e_z)."""
    z = axis / axis.norm()
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    if torch.allclose(z, ez, rtol=0, atol=1e-12):
        return torch.eye(3, dtype=torch.float64)
    helper = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    if abs(float(z[0])) > 0.9:
        helper = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    x = torch.linalg.cross(helper, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=1)


def _joint_matrix(joint_type: str, axis: torch.Tensor, value: float) -> torch.Tensor:
    """[4, 4] float64 transform of a joint at a fixed value (Rodrigues / translation)."""
    T = torch.eye(4, dtype=torch.float64)
    k = axis / axis.norm()
    if joint_type == "revolute":
        K = torch.zeros(3, 3, dtype=torch.float64)
        K[0, 1], K[0, 2], K[1, 2] = -k[2], k[1], -k[0]
        K = K - K.T
        T[:3, :3] = torch.eye(3, dtype=torch.float64) + math.sin(value) * K + (1 - math.cos(value)) * K @ K
    elif joint_type == "prismatic":
        T[:3, 3] = value * k
    return T


def _fuse(frames, learned: set, held: Mapping[str, float]):
    """Fold a serial chain's frames into per-learned-joint static steps (float64).

    World tip = prod_k (S_k J_k(q_k)) with S_k = link_offset_k @ joint_offset_k. Returns
    (A [m, 4, 4], types [m], tip [3]) with world tip = A_0 J_z(q_1) A_1 J_z(q_2) ... J_z(q_m) tip,
    where J_z is a rotation about / translation along the local z axis.
    """
    T = torch.eye(4, dtype=torch.float64)
    A, types = [], []
    for f in frames[1:]:  # frames[0] is the root: its offsets were reset by SerialChain
        for off in (f.link.offset, f.joint.offset):
            if off is not None:
                T = T @ off.get_matrix()[0].to(torch.float64)
        j = f.joint
        if j.joint_type == "fixed":
            continue
        axis = j.axis.detach().to(dtype=torch.float64, device="cpu")
        if j.name not in learned:
            T = T @ _joint_matrix(j.joint_type, axis, float(held.get(j.name, 0.0)))
            continue
        Q = torch.eye(4, dtype=torch.float64)
        Q[:3, :3] = _axis_frame(axis)
        A.append(T @ Q)
        types.append(j.joint_type)
        T = Q.T.clone()  # inverse of a pure rotation
    return torch.stack(A), types, T[:3, 3].clone()


def _step_matrices(A: torch.Tensor, types: Sequence[str]):
    """Row-vector step matrices W [m, 3, 9], biases b [m, 9] (see `_Tensors`)."""
    m = A.shape[0]
    W = torch.zeros(m, 3, 9, dtype=torch.float64)
    b = torch.zeros(m, 9, dtype=torch.float64)
    for j in range(m):
        M, t = A[j, :3, :3], A[j, :3, 3]
        if types[j] == "revolute":
            # M Rz(q) p = cos q (x M0 + y M1) + sin q (x M1 - y M0) + z M2
            W[j, 0, 0:3], W[j, 1, 0:3] = M[:, 0], M[:, 1]
            W[j, 0, 3:6], W[j, 1, 3:6] = M[:, 1], -M[:, 0]
            W[j, 2, 6:9] = M[:, 2]
        else:
            # M (p + q e_z) + t = (M p + t) + q M2: cols 6:9 hold M p, cols 0:3 the constant M2
            W[j, :, 6:9] = M.T
            b[j, 0:3] = M[:, 2]
        b[j, 6:9] = t
    return W, b


class Robot:
    """A serial arm: pytorch-kinematics chain + fused position / Jacobian of the learned joints.

    Attributes: `chain` (pytorch_kinematics.SerialChain), `urdf_path` (Path), `end_link` (str),
    `joint_names` (all movable joints, chain order), `learned_names`, `n_learned`,
    `lower`, `upper` ([n_learned] rad limits of the learned joints), `held` (dict name -> value),
    `dtype`, `device`.
    """

    def __init__(self, chain, urdf_path, end_link, joint_names, learned_names, held,
                 limits, types, tensors: _Tensors, dtype, device):
        self.chain = chain
        self.urdf_path = Path(urdf_path)
        self.end_link = end_link
        self.joint_names = list(joint_names)
        self.learned_names = list(learned_names)
        self.n_learned = len(self.learned_names)
        self.n_joints = len(self.joint_names)
        self.held = dict(held)
        self._limits = dict(limits)          # name -> (lower, upper) or None, rad, all movable
        self._types = list(types)            # learned joint types, chain order
        self._t = tensors
        self.dtype = dtype
        self.device = torch.device(device)
        self._unpack()

    def _unpack(self):
        t = self._t
        self.lower, self.upper = t.lower, t.upper
        # per-joint views for the hot loop (robot dtype)
        self._rev = [ty == "revolute" for ty in self._types]
        self._all_rev = all(self._rev)
        self._params_c = self._make_params(self.dtype)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_urdf(cls, path, end_link: str = "tool", learned_joints: Sequence[str] | None = None,
                  held: Mapping[str, float] | None = None, dtype=torch.float32,
                  device="cpu") -> "Robot":
        """Load `path` (URDF) through pytorch-kinematics as a serial chain ending at `end_link`.

        learned_joints: joint names the controller drives (default: all movable joints, except
            that a 7-joint arm holds its last joint, as in the paper: joints 1-6 learned).
        held: name -> value (rad, or m) for movable joints not learned (default 0).
        Raises RobotError for a missing/malformed file, unknown end link or joint name, a chain
        without movable joints, or a learned joint without limits.
        """
        path = Path(path)
        try:
            data = path.read_bytes()  # bytes: lxml rejects a str with an encoding declaration
        except OSError as e:
            raise RobotError(f"cannot read URDF {path}: {e.strerror or _one_line(e)}") from None
        try:
            with _parser_messages(path):
                chain = pk.build_serial_chain_from_urdf(data, end_link)
        except KeyError:
            try:
                links = pk.build_chain_from_urdf(data).get_link_names()
            except Exception:
                links = []
            raise RobotError(f"unknown end link {end_link!r} in {path}; links: "
                             f"{', '.join(links)}") from None
        except Exception as e:
            raise RobotError(f"malformed URDF {path}: {_one_line(e)}") from None

        # the serial chain's frames root to end link (its names in DFS order: the path, one frame each)
        frames = [chain.find_frame(name) for name in chain.get_frame_names(exclude_fixed=False)]
        movable = [f.joint for f in frames if f.joint.joint_type != "fixed"]
        joint_names = [j.name for j in movable]
        if joint_names != chain.get_joint_parameter_names():  # serial chain: DFS order = path order
            raise RobotError(f"unexpected joint order in {path}: {joint_names}")
        if not movable:
            raise RobotError(f"no movable joints between the root and end link {end_link!r} in {path}")

        if learned_joints is None:
            learned_joints = joint_names[:-1] if len(joint_names) == _PAPER_N_JOINTS else joint_names
        learned_joints = list(learned_joints)
        for n in learned_joints:
            if n not in joint_names:
                raise RobotError(f"unknown learned joint {n!r} in {path}; movable joints: "
                                 f"{', '.join(joint_names)}")
        if len(set(learned_joints)) != len(learned_joints) or not learned_joints:
            raise RobotError(f"learned joints must be distinct and non-empty, got {learned_joints}")
        learned_set = set(learned_joints)
        learned = [n for n in joint_names if n in learned_set]  # chain order
        held = dict(held or {})
        for n in held:
            if n not in joint_names or n in learned_set:
                raise RobotError(f"unknown held joint {n!r} in {path}; held joints: "
                                 f"{', '.join(x for x in joint_names if x not in learned_set)}")
        held = {n: float(held.get(n, 0.0)) for n in joint_names if n not in learned_set}

        limits = {j.name: (None if j.limits is None else (float(j.limits[0]), float(j.limits[1])))
                  for j in movable}
        for n in learned:
            if limits[n] is None:
                raise RobotError(f"joint {n!r} in {path} has no <limit lower upper>; learned joints "
                                 f"need limits")
        A, types, tip = _fuse(frames, learned_set, held)
        W, b = _step_matrices(A, types)

        idx = {n: i for i, n in enumerate(learned + list(held))}
        t = _Tensors(
            lower=torch.tensor([limits[n][0] for n in learned], dtype=torch.float64),
            upper=torch.tensor([limits[n][1] for n in learned], dtype=torch.float64),
            held=torch.tensor(list(held.values()), dtype=torch.float64),
            perm=torch.tensor([idx[n] for n in joint_names], dtype=torch.long),
            W=W, b=b, tip=tip, W_c=W, b_c=b, tip_c=tip,
        ).to(device=device, dtype=dtype)
        chain = chain.to(dtype=dtype, device=device)
        return cls(chain, path, end_link, joint_names, learned, held, limits, types, t, dtype, device)

    def to(self, device=None, dtype=None) -> "Robot":
        """A Robot on `device` with float tensors (and the chain) in `dtype`; self if unchanged."""
        device = self.device if device is None else torch.device(device)
        dtype = self.dtype if dtype is None else dtype
        if device == self.device and dtype == self.dtype:
            return self
        chain = copy.deepcopy(self.chain).to(dtype=dtype, device=device)  # pk's .to is in place
        return Robot(chain, self.urdf_path, self.end_link, self.joint_names, self.learned_names,
                     self.held, self._limits, self._types, self._t.to(device=device, dtype=dtype),
                     dtype, device)

    # ------------------------------------------------------------------ kinematics
    def _make_params(self, dtype):
        """Per-joint views W[j] [3, 9], b[j] [9], the tip step's constant Y [1, 9], tip [3], kz, ez."""
        t = self._t
        y_tip = (t.tip @ t.W[-1] + t.b[-1]).unsqueeze(0).to(dtype)  # float64, then cast
        if dtype == self.dtype:
            W, b, tip = t.W_c, t.b_c, t.tip_c
        else:
            W, b, tip = t.W.to(dtype), t.b.to(dtype), t.tip.to(dtype)
        kz = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                          dtype=dtype, device=self.device)  # row p @ kz = e_z x p
        ez = kz.new_tensor([0.0, 0.0, 1.0])
        return list(W.unbind(0)), list(b.unbind(0)), y_tip, tip, kz, ez

    def _params(self, dtype):
        W, b, *rest = self._params_c if dtype == self.dtype else self._make_params(dtype)
        if torch.compiler.is_compiling():  # W[j], b[j] views inside the graph: 2 graph inputs, not 2 per
            # joint (eagerly the views are made once; compiled, each input costs ~3 us a call)
            t = self._t
            W, b = (t.W_c, t.b_c) if dtype == self.dtype else (t.W.to(dtype), t.b.to(dtype))
        return W, b, *rest

    def position(self, theta: torch.Tensor) -> torch.Tensor:
        """End-link position, fused FK: theta [..., n_learned] rad -> [..., 3] m (theta's dtype)."""
        check_last_dim(theta, self.n_learned, "theta")
        lead = theta.shape[:-1]
        th = theta.reshape(-1, self.n_learned)
        W, b, y_tip, _, _, _ = self._params(th.dtype)
        if written_out(th.shape[0]):
            return self._position_by_joint(th, W, b, y_tip).reshape(*lead, 3)
        c = torch.cos(th).unsqueeze(-1).unbind(1)   # n x [B, 1]
        s = torch.sin(th).unsqueeze(-1).unbind(1)
        q = None if self._all_rev else th.unsqueeze(-1).unbind(1)
        Y = y_tip                                   # [1, 9]: the tip is constant before the last joint
        for j in range(self.n_learned - 1, -1, -1):
            if j < self.n_learned - 1:
                Y = torch.addmm(b[j], p, W[j])      # [B, 9]
            ya, yb, yc = Y.unflatten(1, (3, 3)).unbind(1)  # 3 x [B, 3]
            if self._rev[j]:
                p = torch.addcmul(torch.addcmul(yc, c[j], ya), s[j], yb)  # [B, 3]
            else:
                p = torch.addcmul(yc, q[j], ya)
        if p.shape[0] != th.shape[0]:  # a single prismatic joint: p never met the batch
            p = p.expand(th.shape[0], 3)
        return p.reshape(*lead, 3)

    def _position_by_joint(self, th, W, b, y_tip) -> torch.Tensor:
        """`position`'s pass with the batch innermost (compiled): th [B, n] -> [B, 3].  Each value
        is a [k, B] block (rows: a joint's angle, a coordinate), so inductor vectorises every op
        across configurations; in `position`'s layout the GEMMs are [B, 3] x [3, 9] extern calls
        and the rest loads strided 3- and 9-wide rows (~10 % of a compiled 10-seed sc step)."""
        cols = batch_inner(th.unsqueeze(-1)).squeeze(1)  # [n, B]: each joint's angles contiguous
        c, s = torch.cos(cols).unsqueeze(1), torch.sin(cols).unsqueeze(1)  # [n, 1, B]
        Y = y_tip.view(9, 1)  # the tip is constant before the last joint
        for j in range(self.n_learned - 1, -1, -1):
            if j < self.n_learned - 1:
                Y = b[j].unsqueeze(-1) + (W[j].unsqueeze(-1) * p.unsqueeze(1)).sum(0)  # [9, B] = b + W^T p
            ya, yb, yc = Y[0:3], Y[3:6], Y[6:9]
            p = yc + c[j] * ya + s[j] * yb if self._rev[j] else yc + cols[j] * ya  # [3, B]
        return p.expand(3, th.shape[0]).transpose(0, 1)

    def jacobian(self, theta: torch.Tensor) -> torch.Tensor:
        """Position Jacobian d position / d theta: theta [..., n_learned] -> [..., 3, n_learned] m/rad.

        Analytic, in the same tip-to-base pass: before joint j's step the column is the local
        derivative (e_z x p for revolute, e_z for prismatic), then every later step maps it
        linearly (no translation), exactly as z_j x (p - o_j) in the world frame.
        """
        check_last_dim(theta, self.n_learned, "theta")
        lead = theta.shape[:-1]
        th = theta.reshape(-1, self.n_learned)
        B = th.shape[0]
        W, b, _, tip, kz, ez = self._params(th.dtype)
        c = torch.cos(th)[:, :, None, None].unbind(1)  # n x [B, 1, 1]
        s = torch.sin(th)[:, :, None, None].unbind(1)
        q = th.unsqueeze(-1).unbind(1)                 # n x [B, 1]
        X = tip.expand(B, 1, 3)                        # rows: [p, column_m, ..., column_j+1]
        for j in range(self.n_learned - 1, -1, -1):
            p = X[:, 0]
            if self._rev[j]:
                col = p @ kz                               # e_z x p = (-y, x, 0)
            else:
                col = ez.expand(B, 3)
            X = torch.cat([X, col.unsqueeze(1)], dim=1)   # [B, r, 3]
            Y = X @ W[j]                                  # [B, r, 9], bias added to p only
            if self._rev[j]:
                Z = torch.addcmul(torch.addcmul(Y[..., 6:9], c[j], Y[..., 0:3]), s[j], Y[..., 3:6])
                Z = torch.cat([Z[:, :1] + b[j][6:9], Z[:, 1:]], dim=1)
            else:
                p_new = Y[:, 0, 6:9] + b[j][6:9] + q[j] * b[j][0:3]
                Z = torch.cat([p_new.unsqueeze(1), Y[:, 1:, 6:9]], dim=1)
            X = Z
        J = X[:, 1:].flip(1).transpose(1, 2)           # [B, 3, n_learned]
        return J.reshape(*lead, 3, self.n_learned)

    def full_angles(self, theta: torch.Tensor) -> torch.Tensor:
        """theta [..., n_learned] -> all movable joint values [..., n_joints] in chain order."""
        check_last_dim(theta, self.n_learned, "theta")
        held = self._t.held.to(dtype=theta.dtype).expand(*theta.shape[:-1], -1)
        return torch.cat([theta, held], dim=-1)[..., self._t.perm]

    def chain_position(self, theta: torch.Tensor) -> torch.Tensor:
        """Reference path through `chain.forward_kinematics`: [..., n_learned] -> [..., 3] m.

        The chain works in the robot's dtype; the result is cast back to theta's dtype.
        """
        full = self.full_angles(theta).to(dtype=self.dtype, device=self.device)
        T = self.chain.forward_kinematics(full.reshape(-1, self.n_joints)).get_matrix()  # [B, 4, 4]
        return T[:, :3, 3].reshape(*theta.shape[:-1], 3).to(theta.dtype)

    # ------------------------------------------------------------------ reporting
    def describe(self) -> str:
        """A few lines: URDF, end link, joints with limits (deg), learned or held."""
        lines = [f"URDF: {self.urdf_path}", f"end link: {self.end_link}",
                 f"joints ({self.n_learned} learned of {self.n_joints}):"]
        for n in self.joint_names:
            lim = self._limits[n]
            lim_s = "no limits" if lim is None else \
                f"[{math.degrees(lim[0]):g}, {math.degrees(lim[1]):g}] deg"
            role = "learned" if n in self.learned_names else f"held at {self.held[n]:g}"
            lines.append(f"  {n}: {lim_s}, {role}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (f"Robot({str(self.urdf_path)!r}, end_link={self.end_link!r}, learned="
                f"{self.learned_names}, dtype={self.dtype}, device={self.device})")
