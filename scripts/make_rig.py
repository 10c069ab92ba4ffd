"""Choose the default stereo rig (conf/camera/default.yaml) and print its figures.

Two mirror-symmetric look-at cameras at eye = (+-X, Y, Z) aimed at the workspace box centre
(0, 0.55, 0.25); box x in [-0.3, 0.3], y in [0.3, 0.8], z in [0, 0.5] m. A grid search keeps
placements whose eight box corners lie at least MIN_MARGIN px inside both 320x240 images, whose eyes
are out of the arm's reach (> 1.5 m from the base), in front of the workspace, 0.8-1.5 m apart and
0.5-1.5 m high (a real stereo angle, looking down on the box), with mm/px at the box centre within
0.07 of 3.1 (paper Table III), and picks the one with the widest worst-corner margin
(eyes on a 5 cm grid, so the YAML stays readable).

    python scripts/make_rig.py            # search and print the best placement
    python scripts/make_rig.py --check    # print the figures of conf/camera/default.yaml
"""

from __future__ import annotations

import argparse
import itertools

import torch

from vmc_torch.camera import StereoRig, TsaiCamera

BOX_LO, BOX_HI = (-0.3, 0.3, 0.0), (0.3, 0.8, 0.5)
CENTRE = (0.0, 0.55, 0.25)
INTR = dict(f=4.0, kappa1=1e-2, dx=0.01, dy=0.01, width=320, height=240, sx=1.0)
TARGET_MM_PER_PX = 3.1
MM_PER_PX_TOL = 0.07
MIN_MARGIN = 8.0


def corners() -> torch.Tensor:
    return torch.tensor(list(itertools.product(*zip(BOX_LO, BOX_HI))), dtype=torch.float64)


def margins(rig: StereoRig) -> list[float]:
    """Worst distance (px) of a box corner from an image edge, per camera (negative = outside)."""
    out = []
    x = corners()
    torch.set_grad_enabled(False)
    for c in rig.cameras:
        uv = c.project(x)
        m = torch.stack([uv[:, 0], c.width - uv[:, 0], uv[:, 1], c.height - uv[:, 1]], -1)
        z_ok = bool((c.world_to_camera(x)[:, 2] > 0).all())
        out.append(float(m.min()) if z_ok else float("-inf"))
    torch.set_grad_enabled(True)
    return out


def rig_at(X: float, Y: float, Z: float) -> StereoRig:
    return StereoRig([TsaiCamera.look_at((s * X, Y, Z), CENTRE, name=n, dtype=torch.float64,
                                         **INTR) for s, n in ((-1, "left"), (1, "right"))])


def report(rig: StereoRig) -> str:
    m = margins(rig)
    return (f"{rig.describe()}\nmm/px at box centre {rig.mm_per_px(CENTRE):.3f}; "
            f"worst corner margin {m[0]:.1f} px (cam 1), {m[1]:.1f} px (cam 2)")


def search() -> tuple[float, float, float]:
    best = None
    for X in torch.arange(0.40, 0.76, 0.05).tolist():      # baseline 0.8 .. 1.5 m
        for Y in torch.arange(1.2, 2.4, 0.05).tolist():
            for Z in torch.arange(0.5, 1.5, 0.05).tolist():   # at/above the box top, looking down
                if (X * X + Y * Y + Z * Z) ** 0.5 < 1.5:
                    continue
                rig = rig_at(X, Y, Z)
                m = min(margins(rig))
                if m < MIN_MARGIN:
                    continue
                if abs(rig.mm_per_px(CENTRE) - TARGET_MM_PER_PX) > MM_PER_PX_TOL:
                    continue
                key = (-round(m, 1), Z)  # widest margin, then the lower camera
                if best is None or key < best[0]:
                    best = (key, (round(X, 2), round(Y, 2), round(Z, 2)))
    assert best is not None, "no placement satisfies the constraints"
    return best[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="report conf/camera/default.yaml")
    args = ap.parse_args()
    if args.check:
        print(report(StereoRig.default(dtype=torch.float64)))
        return
    X, Y, Z = search()
    print(f"eyes (+-{X}, {Y}, {Z}) -> target {CENTRE}")
    print(report(rig_at(X, Y, Z)))


if __name__ == "__main__":
    main()
