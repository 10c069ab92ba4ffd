# Default stereo rig: two fixed eye-to-hand cameras (Tsai model, paper §2.3), 320x240 px as in the
# paper's experiments, f = 4 mm, 10 um pixels, mild barrel distortion kappa1 = 0.01 1/mm^2.
# Placement chosen by scripts/make_rig.py: mirror-symmetric eyes on a 5 cm grid, in front of the
# workspace box x [-0.3, 0.3], y [0.3, 0.8], z [0, 0.5] m and out of the arm's reach (2.03 m from
# the base), 1.0 m baseline, both aimed at the box centre (0, 0.55, 0.25). Figures
# (`python scripts/make_rig.py --check`): 3.16 mm/px at the box centre (paper Table III: ~3.1),
# worst box-corner margin 17.5 px from an image edge in each camera.
# Hydra loads this as config group `camera`; the entries may also be written in the explicit form
# (name, rx, ry, rz, tx, ty, tz, f, kappa1, cx, cy, sx, dx, dy, width, height), as calibration does.
cameras:
  - name: left
    eye: [-0.5, 1.9, 0.5]      # m, world frame (robot base at the origin, z up)
    target: [0.0, 0.55, 0.25]  # m
    up: [0.0, 0.0, 1.0]
    f: 4.0                     # mm
    kappa1: 0.01               # 1/mm^2, Tsai: x_u = x_d (1 + kappa1 r_d^2)
    dx: 0.01                   # mm per sensor element
    dy: 0.01
    sx: 1.0
    width: 320                 # px
    height: 240                # px; cx, cy default to the image centre
  - name: right
    eye: [0.5, 1.9, 0.5]
    target: [0.0, 0.55, 0.25]
    up: [0.0, 0.0, 1.0]
    f: 4.0
    kappa1: 0.01
    dx: 0.01
    dy: 0.01
    sx: 1.0
    width: 320
    height: 240
