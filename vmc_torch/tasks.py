"""Test tasks (paper §5.3): isolated targets, the straight line Eq. (34), the ellipse Eq. (35),
and a user's CSV of Cartesian targets.  A task knows the plant, not the learner's internals."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, Iterable

import torch

from .criteria import Criterion
from .errors import DataError
from .metrics import concat_targets, reach_errors


def isolated_targets(plant, n: int, generator: torch.Generator) -> Dict[str, torch.Tensor]:
    """§5.3.1: n random reachable, visible targets (x [n, 3] m, u [n, 4] px), and for the lazy arm
    the configuration the arm is in when each query arrives (theta_current [n, 6] rad): an
    independent random reachable pose, as if left there by an earlier task."""
    _, x, _ = plant.sample_workspace(n, generator)
    theta_c, _, _ = plant.sample_workspace(n, generator)
    return {"x": x, "u": plant.project(x), "theta_current": theta_c}


def line_points(n: int = 600) -> torch.Tensor:
    """Eq. (34): y = 5/6 x + 11/20, z = 5/6 (x + 0.3), -0.3 <= x <= 0.3 m; [n, 3] m."""
    x = torch.linspace(-0.3, 0.3, n, dtype=torch.float64)
    return torch.stack([x, 5 / 6 * x + 11 / 20, 5 / 6 * (x + 0.3)], dim=-1)


def ellipse_points(n: int = 628) -> torch.Tensor:
    """Eq. (35): x = 0.2 sin t, y = 0.5 + 0.2 cos t, z = 5/6 (x + 0.3), t in [0, 2 pi); [n, 3] m."""
    t = torch.arange(n, dtype=torch.float64) * (2 * math.pi / n)
    x = 0.2 * torch.sin(t)
    return torch.stack([x, 0.5 + 0.2 * torch.cos(t), 5 / 6 * (x + 0.3)], dim=-1)


def csv_points(path: str | Path, plant, space: str = "world") -> torch.Tensor:
    """A CSV of targets, one per row (a header row is allowed), tracked in order: space="world"
    x,y,z in metres -> [n, 3] m; space="image" x1,y1,x2,y2 in pixels (§5.4.2) -> [n, 4] px.
    Non-numeric or non-finite cells, a wrong column count, targets outside the workspace box or
    not visible in both cameras (pixels: outside either image) are refused with one line."""
    cols, what = (3, "x,y,z (m)") if space == "world" else (4, "x1,y1,x2,y2 (px)")
    p = Path(path)
    if not p.is_file():
        raise DataError(f"task.path: no such CSV file {str(p)!r}")
    rows = []
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"task.path: cannot read {str(p)!r} as text ({err})") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        cells = [c.strip() for c in line.split(",")]
        if not line.strip():
            continue
        if len(cells) != cols:
            raise DataError(f"{p}:{lineno}: expected {cols} columns {what}, got {len(cells)}")
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if lineno == 1 and not rows:
                continue  # header
            raise DataError(f"{p}:{lineno}: non-numeric value in {line.strip()!r}; expected {what}") from None
        if not all(math.isfinite(v) for v in values):
            raise DataError(f"{p}:{lineno}: non-finite value in {line.strip()!r}")
        rows.append(values)
    if not rows:
        raise DataError(f"{p}: no targets (expected rows {what})")
    x = torch.tensor(rows, dtype=torch.float64)
    if space == "image":
        size = plant.rig.image_size.to(torch.float64).cpu()
        inside = ((x >= 0) & (x <= size)).all(dim=-1)
        if not bool(inside.all()):
            i = int((~inside).nonzero()[0, 0])
            raise DataError(f"{p}: target {i + 1} {rows[i]} px is outside the images (0..{size.tolist()})")
        return x
    inside = plant.in_box(x.to(plant.box_lo))
    if not bool(inside.all()):
        i = int((~inside).nonzero()[0, 0])
        lo, hi = ([round(v, 6) for v in b.tolist()] for b in (plant.box_lo, plant.box_hi))  # not float32 digits
        raise DataError(f"{p}: target {i + 1} {rows[i]} is outside the workspace box lo={lo} hi={hi} m")
    seen = plant.rig.visible(x.to(plant.box_lo))
    if not bool(seen.all()):
        i = int((~seen).nonzero()[0, 0])
        raise DataError(f"{p}: target {i + 1} {rows[i]} is not visible in both cameras")
    return x


def run_isolated(learner, uplant, targets: Dict[str, torch.Tensor], criteria: Iterable[Criterion],
                 fine_steps: int, chunk: int = 8192, compile: bool = False,
                 backend: str = "inductor") -> Dict[str, Dict[str, torch.Tensor]]:
    """Reach every target with every seed's network, per criterion, in chunks of targets.
    -> {criterion: reach_errors dict of [k+1, S, T] tensors}.  compile: each chunk's reach through
    torch.compile(fullgraph=True): a graph per criterion and chunk shape (a shorter last chunk is
    its own graph; padding it instead would change the reach: the probe budget is a share of the
    batch)."""
    from .learners.compiled import compile_function

    plant, norm = uplant.plant, uplant.norm
    S = learner.n_seeds
    u_half = norm.u_half.to(plant.dtype)
    T = targets["x"].shape[0]
    step = max(1, chunk // S)
    reach = lambda u, tc, crit: learner.reach(u, uplant, crit, tc, fine_steps)  # noqa: E731
    if compile:
        reach = compile_function(reach, plant.device, "the reach runs eagerly", backend=backend) or reach
    criteria = list(criteria)
    parts = [[] for _ in criteria]

    def chunk(a: int):
        u_px = targets["u"][a:a + step]
        u = norm.u_to_unit(u_px).expand(S, -1, -1)
        return targets["x"][a:a + step], u_px, u, norm.theta_to_unit(targets["theta_current"][a:a + step]).expand(S, -1, -1)

    def reach_chunk(i: int, x, u_px, u, tc) -> None:
        parts[i].append(reach_errors(reach(u, tc, criteria[i]), x, u_px, u_half))

    if not uplant.draws_noise:  # chunk by chunk, each with every criterion: they share its candidates
        for a in range(0, T, step):
            x, u_px, u, tc = chunk(a)
            with learner.shared_query(u, tc):
                for i in range(len(criteria)):
                    reach_chunk(i, x, u_px, u, tc)
    else:  # a noise stream: criterion by criterion, each reach drawing the noise it always drew
        for i in range(len(criteria)):
            for a in range(0, T, step):
                reach_chunk(i, *chunk(a))
    return {(crit if isinstance(crit, str) else getattr(crit, "__name__", "custom")): concat_targets(p)
            for crit, p in zip(criteria, parts)}
