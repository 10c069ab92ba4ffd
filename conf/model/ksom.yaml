# The standard SOM of §3, Eqs. (5)-(16): the baseline.
# Table III: (eta_w, eta_t, eta_a, sigma) = (0.1, 0.2, 0.9, 0.1), read as the final values of
# the Eq. (16) schedules; no hard limiter by default (the paper's baseline has none).
name: ksom
lattice: [7, 7, 7]
schedule: exponential
eta_w: [1.0, 0.1]
eta_t: [1.0, 0.2]
eta_a: [0.9, 0.9]
sigma: [3.0, 0.1]
limiter: false
a_init_scale: 0.1
