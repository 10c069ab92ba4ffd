# A lab's image sensor (paper §5.4): LED centroid noise and whole-pixel measurements, in the
# workspace box of Table II. Select with `plant=imperfect`. The other imperfections of the
# sim-to-real experiment (link lengths, joint zero offsets, camera placement) are not plant-config
# keys: they are arguments of vmc_torch.imperfect.make_true_plant / scripts/sim2real.py, and
# results/REPORT.md lists the values used (defaults: d_i +-3 mm, joint zeros +-1 deg, camera
# rx/ry/rz +-0.3 deg and tx/ty/tz +-5 mm).
box_lo: [-0.3, 0.3, 0.0]
box_hi: [0.3, 0.8, 0.5]
noise_px: 0.3
round_px: true
