# §4.2 as written: sub-clustering SOM, Eqs. (20)-(26).
# Table III gives one value per parameter (eta_w, eta_t, eta_a, sigma) = (0.1, 0.5, 0.9, 1.5);
# we read them as the final values of the Eq. (16) schedules and choose the initial ones.
name: sc_paper
lattice: [7, 7, 7]
schedule: exponential
eta_w: [1.0, 0.1]
eta_t: [0.5, 0.5]
eta_a: [0.9, 0.9]
sigma: [3.0, 1.5]
limiter: true
a_init_scale: 0.1
K: 1.0
sigma_sub: 0.1
capacity: 48
a_init: nearest
