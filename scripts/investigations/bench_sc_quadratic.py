"""Training time of `sc` with the quadratic local inverse (the default) against the linear one
(the defaults before issue 13), eager, one process, one torch thread, alternating so both see the
same load (through vmc_torch.pipeline.train, as the entry point trains):

    PYTHONPATH=. python scripts/investigations/bench_sc_quadratic.py [n_train] [n_seeds] [repeats]   (10000 2 2)
"""
import sys

import torch

from vmc_torch import pipeline
from vmc_torch.plant import Plant

LINEAR = dict(quadratic=False, track_error=0.0, max_error_ratio=0.0)  # the defaults before issue 13


def main():
    N, S, repeats = (int(a) for a in (sys.argv[1:] + ["10000", "2", "2"][len(sys.argv) - 1:])[:3])
    torch.set_num_threads(1)
    plant = Plant.default(device="cpu", dtype=torch.float32)
    for _ in range(repeats):
        for name, over in (("linear (old default)", LINEAR), ("quadratic (default)", {})):
            out = pipeline.train(plant, {"name": "sc", **over}, list(range(S)), N, workers=1, compile="false")
            print(f"{name:22s} {out.train_seconds:6.1f} s  ({N} samples x {S} seeds)", flush=True)


if __name__ == "__main__":
    main()
