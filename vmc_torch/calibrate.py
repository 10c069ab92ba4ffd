"""`python -m vmc_torch.calibrate points=FILE.csv [check=HELDOUT.csv] [width=320 height=240
dx=0.01 dy=0.01] [name=left] [hydra.run.dir=DIR]`

Tsai calibration of one camera from a points file (header `xw,yw,zw,xf,yf`: world coordinates
in m, frame-buffer coordinates in px, one point a row, >= 7 non-coplanar points). Writes into the
Hydra run directory (default `outputs/calibrate/<date_time>`):

- `camera.yaml`: the camera as one entry in the explicit form of conf/camera/ (name, rx, ry, rz,
  tx, ty, tz, f, kappa1, cx, cy, sx, dx, dy, width, height); load it with
  `TsaiCamera.from_config(yaml.safe_load(open("camera.yaml")))`, or list two such entries under
  `cameras:` in conf/camera/<rig>.yaml and run with `camera=<rig>`.
- `calibration.json`: {name, points, n_points, params: {11 parameters}, dx, dy, width, height,
  train_px: {mean, max}, check_px: {mean, max} (with check=), n_check, linear: {params,
  train_px}, lm: {iterations, reason, cost_initial, cost_final}}.

`python -m vmc_torch.calibrate make_data=true [n_points=100 n_check=100 noise_px=0.3
round_px=true seed=0 out=DIR]` writes synthetic points files from the configured plant (default:
the PowerCube and conf/camera/default.yaml): `<camera>.csv` and `<camera>_check.csv` per camera
(left.csv, right.csv, left_check.csv, right_check.csv) and `rig_true.yaml` (the true rig,
explicit form), into `out` (default: the run directory). With `rendered=true
[led_offset=[0,0,0.03]]` the points are rendered detections instead (vmc_torch.render, the [sim]
extra): the LED's measured centroids in pybullet's images of both cameras, world coordinates from
pybullet's link state; noise_px and round_px do not apply.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
import yaml
from omegaconf import OmegaConf

from .calibration import (calibrate, make_calibration_data, read_points_csv, reprojection_error,
                          write_points_csv)
from .cli import entry_point
from .config import validate_calibrate_app
from .errors import DataError


def _run_dir() -> Path:
    from hydra.core.hydra_config import HydraConfig

    return Path(HydraConfig.get().runtime.output_dir)


def make_data(cfg) -> None:
    from .plant import Plant, SensorNoise

    robot, camera = OmegaConf.to_container(cfg.robot), OmegaConf.to_container(cfg.camera)
    g = torch.Generator().manual_seed(int(cfg.seed))
    if cfg.rendered:  # the LED's centroids measured in pybullet's images (vmc_torch.render; no added noise)
        from .render import RenderedPlant, calibration_detections

        plant = RenderedPlant.build(robot, camera, {}, dtype=torch.float64, led_offset=list(cfg.led_offset))
        noise = SensorNoise(0.0, False)
        xw, uv = calibration_detections(plant, cfg.n_points, g)
        held = calibration_detections(plant, cfg.n_check, g) if cfg.n_check > 0 else None
    else:
        plant = Plant.from_config(robot, camera, {}, dtype=torch.float64)
        noise = SensorNoise(float(cfg.noise_px), bool(cfg.round_px))
        xw, uv = make_calibration_data(plant, cfg.n_points, g, noise=noise)
        held = make_calibration_data(plant, cfg.n_check, g, noise=noise) if cfg.n_check > 0 else None
    out = Path(cfg.out) if cfg.out else _run_dir()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DataError(f"cannot create output folder {str(out)!r}: {e.strerror or e}") from None
    names = []
    for k, cam in enumerate(plant.rig.cameras):
        write_points_csv(out / f"{cam.name}.csv", xw, uv[k])
        names.append(f"{cam.name}.csv")
        if held is not None:
            write_points_csv(out / f"{cam.name}_check.csv", held[0], held[1][k])
            names.append(f"{cam.name}_check.csv")
    (out / "rig_true.yaml").write_text(
        "# the true rig the points were made from (explicit form, vmc_torch.calibrate make_data)\n"
        + yaml.safe_dump(plant.rig.to_config(), sort_keys=False))
    print(f"wrote {', '.join(names)} and rig_true.yaml to {out} ({cfg.n_points} + {cfg.n_check} "
          f"points per camera, noise {noise.std_px} px{', rounded' if noise.round_px else ''})")


@entry_point("calibrate")
def main(cfg) -> None:
    validate_calibrate_app(cfg)
    if cfg.make_data:
        make_data(cfg)
        return
    xw, uv = read_points_csv(cfg.points)
    name = cfg.name or Path(cfg.points).stem or "camera"
    check = read_points_csv(cfg.check) if cfg.check else None
    try:
        cam, report = calibrate(xw, uv, width=cfg.width, height=cfg.height, dx=cfg.dx, dy=cfg.dy,
                                name=name, iters=cfg.iters, cx=cfg.cx, cy=cfg.cy)
    except DataError as e:
        raise DataError(f"points file {cfg.points!r}: {e}") from None
    entry = cam.to_config()
    result = {"name": name, "points": str(cfg.points), "n_points": report["n_points"],
              "params": {k: v for k, v in entry.items()
                         if k not in ("name", "dx", "dy", "width", "height")},
              "dx": entry["dx"], "dy": entry["dy"], "width": entry["width"],
              "height": entry["height"], "train_px": report["train_px"]}
    if check is not None:
        result["check"] = str(cfg.check)
        result["n_check"] = int(check[0].shape[0])
        result["check_px"] = reprojection_error(cam, *check)
    result["linear"] = {"params": report["linear"], "train_px": report["linear_px"]}
    result["lm"] = report["lm"]
    run_dir = _run_dir()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "camera.yaml").write_text(
        f"# camera '{name}' calibrated by vmc_torch.calibrate from {cfg.points} "
        f"({report['n_points']} points); explicit form: TsaiCamera.from_config loads it,\n"
        f"# or list it under `cameras:` in conf/camera/<rig>.yaml\n"
        + yaml.safe_dump(entry, sort_keys=False))
    (run_dir / "calibration.json").write_text(json.dumps(result, indent=2))
    tr = report["train_px"]
    line = (f"camera '{name}': f {entry['f']:.4f} mm, kappa1 {entry['kappa1']:.4g} 1/mm^2, "
            f"centre ({entry['cx']:.2f}, {entry['cy']:.2f}) px, sx {entry['sx']:.5f}; "
            f"train {tr['mean']:.3f} px mean, {tr['max']:.3f} px max ({report['n_points']} points)")
    if check is not None:
        c = result["check_px"]
        line += f"; check {c['mean']:.3f} px mean, {c['max']:.3f} px max ({result['n_check']} points)"
    print(line)
    print(f"wrote {run_dir / 'camera.yaml'} and {run_dir / 'calibration.json'}")


if __name__ == "__main__":
    main()
