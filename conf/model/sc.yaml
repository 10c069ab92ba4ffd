# vmc_torch's own redundancy-preserving SOM (the default): §4.2's architecture with the changes
# documented in vmc_torch/learners/redundant.py, each behind its own flag (README: ablation).
name: sc
lattice: [7, 7, 7]
schedule: exponential
eta_w: [1.0, 0.1]
eta_t: [0.5, 0.5]
eta_a: [0.9, 0.9]
sigma: [3.0, 0.3]     # sc_paper keeps Table III's 1.5: a wide final neighbourhood contracts w (README)
limiter: true
a_init_scale: 0.1
K: 1.0
sigma_sub: 0.1
capacity: 48
a_init: nearest
anchor: true
jacobian: rls
forget: 0.9
ridge: 1.0e-4
explore: 0.05
min_moves: 50
backtracks: 3
limit_aware: true
anchor_radius: 0.05     # normalised image units (about 8 px)
max_cond_ratio: 2.0
online_anchor_eta: 0.5   # online=true only: anchors learn the deployed plant's bias
online_anchor_sigma: 1.5
broyden: true
probe: 3           # a stalled reach (a fine step kept > stall_ratio of an error > stall_px)
probe_step: 0.01   # measures the image Jacobian by one move of each joint (normalised step),
restarts: 0        # then moves to the criterion's next candidate (adds nothing after probes here: README)
stall_ratio: 0.5
stall_px: 0.3      # px: keep it above the sensor noise floor
