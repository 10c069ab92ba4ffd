"""How far a seed's network depends on where and with whom it is trained, through the library
(vmc_torch.pipeline.train), as one Markdown table.

    PYTHONPATH=. python scripts/batch_invariance.py                        # 50,000 samples, every learner
    PYTHONPATH=. python scripts/batch_invariance.py --n-train 5000 --learners ksom --compile off

1. workers: n_seeds = 8 trained with workers = 1, 2 and 4, seeds_per_batch = 2 (four batches;
   with the default, 10, the 8 seeds are one batch in one process whatever workers says), every
   checkpoint tensor compared bit for bit.
2. batch-mates: seed 2 trained alone, in the batch 0-3 and in the batch 0-19 (seeds_per_batch = 20:
   one batch each); the largest difference of any of its state tensors from the alone run, and
   (every learner) its isolated-target error after one fine step, mm (LA, 2,000 targets).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
import yaml

from vmc_torch import pipeline
from vmc_torch.paths import conf_dir


def seed_state(run, position: int):
    """The state of the network at `position` on the seed axis, banks cut to its live slots."""
    lr = run.learner.select_seeds([position])
    lr.compact()
    return lr, lr.state_dict()


def largest_difference(a, b) -> float:
    worst = 0.0
    for k in a:
        x, y = a[k], b[k]
        if x.shape != y.shape:  # a bank of another capacity: compare the common slots
            n = min(x.shape[2], y.shape[2])
            x, y = x[:, :, :n], y[:, :, :n]
        worst = max(worst, (x.double() - y.double()).abs().max().item() if x.is_floating_point()
                    else float((x != y).any()))
    return worst


def error_mm(plant, learner) -> float:
    errors = pipeline.evaluate_isolated(learner, plant, 2000, ["la"], 1)
    return pipeline.reports(errors, 1)["la"]["cartesian_mm"]["mean"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-train", type=int, default=50_000)
    ap.add_argument("--learners", default="ksom,sc_paper,sc")
    ap.add_argument("--compile", default="off,on", help="off,on | off | on")
    ap.add_argument("--parts", default="workers,mates", help="workers,mates | workers | mates")
    ap.add_argument("--out", default="results/batch_invariance.md")
    args = ap.parse_args(argv)
    camera = yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())
    plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"}, camera, {})
    lines, started, load = [], time.strftime("%Y-%m-%d %H:%M"), os.getloadavg()[0]
    work = [("workers", "| learner | compile | seeds_per_batch | workers 1 vs 2 | workers 1 vs 4 |", "|---|---|---|---|---|"),
            ("mates", "| learner | compile | seed 2 in 0-3: largest state difference | in 0-19 | seed 2 mm: alone "
             "| in 0-3 | in 0-19 |", "|---|---|---|---|---|---|---|")]
    for part, head, rule in work:
        if part not in args.parts:
            continue
        lines += ["", head, rule]
        for name in args.learners.split(","):
            for mode in args.compile.split(","):
                compile = "true" if mode == "on" else "false"
                model = {"name": name}
                if part == "workers":
                    for spb in (2,):
                        runs = [pipeline.train(plant, model, list(range(8)), args.n_train, workers=w,
                                               seeds_per_batch=spb, compile=compile) for w in (1, 2, 4)]
                        states = [r.learner.state_dict() for r in runs]
                        same = ["identical" if all(torch.equal(s[k], states[0][k]) for k in s) else
                                f"differ ({largest_difference(states[0], s):.3g})" for s in states[1:]]
                        lines.append(f"| {name} | {mode} | {spb or pipeline.SEEDS_PER_BATCH} | {same[0]} | {same[1]} |")
                        print(lines[-1], file=sys.stderr, flush=True)
                else:
                    alone = pipeline.train(plant, model, [2], args.n_train, compile=compile)
                    in4 = pipeline.train(plant, model, [0, 1, 2, 3], args.n_train, compile=compile, seeds_per_batch=20)
                    in20 = pipeline.train(plant, model, list(range(20)), args.n_train, compile=compile,
                                          seeds_per_batch=20)
                    ref, ref_state = seed_state(alone, 0)
                    others = [seed_state(in4, 2), seed_state(in20, 2)]
                    diffs = [largest_difference(ref_state, s) for _, s in others]
                    mm = [error_mm(plant, lr) for lr in (ref, others[0][0], others[1][0])]
                    lines.append(f"| {name} | {mode} | {diffs[0]:.3g} | {diffs[1]:.3g} | {mm[0]:.2f} | {mm[1]:.2f} "
                                 f"| {mm[2]:.2f} |")
                    print(lines[-1], file=sys.stderr, flush=True)
    text = (f"# How far a seed's network depends on its batch\n\n`PYTHONPATH=. python scripts/batch_invariance.py "
            f"{' '.join(argv or sys.argv[1:])}`\n\n- started {started}; n_train = {args.n_train:,}; CPU "
            f"{pipeline.cpu_model()}, {os.cpu_count()} cores, ISA {torch.backends.cpu.get_cpu_capability()}; torch "
            f"{torch.__version__}; load average at start {load:.1f}\n" + "\n".join(lines) + "\n")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
