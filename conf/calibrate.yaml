# python -m vmc_torch.calibrate points=FILE.csv [check=HELDOUT.csv] [width=320 height=240
#     dx=0.01 dy=0.01] [name=left]
#   Tsai calibration of one camera (vmc_torch.calibration: linear two-stage method, then
#   Levenberg-Marquardt on all 11 parameters). Points files: header xw,yw,zw,xf,yf, one point a
#   row, world coordinates in m, frame-buffer coordinates in px; at least 7 non-coplanar points.
#   Writes into the run directory:
#     camera.yaml       one camera entry in the explicit form (name, rx, ry, rz, tx, ty, tz, f,
#                       kappa1, cx, cy, sx, dx, dy, width, height): TsaiCamera.from_config loads it;
#                       put two of them under `cameras:` in conf/camera/<rig>.yaml to use the rig.
#     calibration.json  every parameter, the linear stage's estimate, train_px {mean, max} (and
#                       check_px {mean, max} with check=), Levenberg-Marquardt statistics.
#
# python -m vmc_torch.calibrate make_data=true [n_points=100 n_check=100 noise_px=0.3
#     round_px=true seed=0 out=DIR] [camera=... robot.urdf=...]
#   Synthetic data: the arm carries its LED to random joint configurations seen by both cameras
#   of the configured plant (default: PowerCube + conf/camera/default.yaml). Writes into out (or
#   the run directory) <camera>.csv and <camera>_check.csv for each camera (e.g. left.csv,
#   right.csv, left_check.csv, right_check.csv) and rig_true.yaml (the true cameras, explicit form).
defaults:
  - calibrate_schema
  - robot: powercube
  - camera: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

points: null
check: null
name: null
width: 320
height: 240
dx: 0.01
dy: 0.01
iters: 50
make_data: false
n_points: 100
n_check: 100
noise_px: 0.3
round_px: true
seed: 0
out: null

hydra:
  run:
    dir: outputs/calibrate/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
