"""Training time of `sc` with the quadratic local inverse (the default) against the linear one
(the defaults before issue 13), alternating in one process so both see the same load:

    PYTHONPATH=. python scripts/bench_sc_quadratic.py [n_train] [n_seeds] [repeats]   (10000 2 2)
"""
import sys
import time

import torch

from vmc_torch.learners import UnitPlant, build_learner
from vmc_torch.pipeline import seed_generators
from vmc_torch.plant import Plant

LINEAR = dict(quadratic=False, track_error=0.0, max_error_ratio=0.0)  # the defaults before issue 13


def main():
    N, S, repeats = (int(a) for a in (sys.argv[1:] + ["10000", "2", "2"][len(sys.argv) - 1:])[:3])
    torch.set_num_threads(1)
    plant = Plant.default(device="cpu", dtype=torch.float32)
    seeds = list(range(S))
    parts = [plant.sample_workspace(N, generator=g, chunk=4096) for g in seed_generators(seeds, "cpu", 1)]
    norm = plant.normaliser
    theta = norm.theta_to_unit(torch.stack([p[0] for p in parts]))
    u = norm.u_to_unit(torch.stack([p[2] for p in parts]))
    for _ in range(repeats):
        for name, over in (("linear (old default)", LINEAR), ("quadratic (default)", {})):
            lr = build_learner("sc", S, N, 6, "cpu", torch.float32, **over)
            lr.init_state(seed_generators(seeds, "cpu", 0))
            per = [lr.draw_streams(N, g) for g in seed_generators(seeds, "cpu", 2)]
            streams = {k: torch.stack([p[k] for p in per]) for k in per[0]}
            t = time.perf_counter()
            lr.fit(u, theta, UnitPlant(plant, limiter=lr.limiter), streams=streams)
            print(f"{name:22s} {time.perf_counter() - t:6.1f} s  ({N} samples x {S} seeds)", flush=True)


if __name__ == "__main__":
    main()
