"""Process CPU time of one compiled training step on a trained network (its banks full, late in
training): the figure the step's speed work is measured by. End-to-end train_seconds on this
shared 2-core machine moved by up to 30 % between identical runs (sc, 20 seeds: 126.0 and 161.4 s
for the same code); this moves by a few per cent.

    PYTHONPATH=. python scripts/bench_step.py outputs/<run>/checkpoint.safetensors
    PYTHONPATH=. python scripts/bench_step.py <checkpoint> --seeds 10 --steps 3000 --profile

The learner (the first --seeds networks of the checkpoint, all by default) goes on training from
step --t (default 80 % of n_train) on its own seeds' data and random streams, one torch thread,
the step compiled and run as `fit` runs it (vmc_torch.learners.compiled.StepRunner). After one
call that compiles (--warmup steps: every shape a step takes late in training), --blocks blocks of
--steps / --blocks steps are timed; it prints the ms per step of each block (process CPU time) and
their minimum. --eager: the eager step instead. --steps-per-call k > 1: each block is a call of
Learner.fit on its samples, k steps a compiled call. --profile adds torch.profiler's table over
300 more steps.
"""
from __future__ import annotations

import argparse
import time

import torch

from vmc_torch import pipeline
from vmc_torch.learners import UnitPlant
from vmc_torch.learners.compiled import StepRunner


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--seeds", type=int, default=0, help="the first n networks (0: all)")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--blocks", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=300, help="steps run (and compiled) before the timed blocks")
    ap.add_argument("--t", type=int, default=-1, help="the step training resumes from (-1: 80 %% of n_train)")
    ap.add_argument("--eager", action="store_true", help="time the eager step")
    ap.add_argument("--steps-per-call", type=int, default=1,
                    help="k > 1: the blocks run through Learner.fit(compile=True, steps_per_call=k), k steps a graph")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    loaded = pipeline.load(args.checkpoint)
    learner, plant = loaded.learner, loaded.plant
    n = args.seeds or learner.n_seeds
    if n < learner.n_seeds:
        learner = learner.select_seeds(range(n))
    seeds = loaded.meta["seeds"][:n]
    n_train = learner.n_train
    t0 = int(0.8 * n_train) if args.t < 0 else args.t
    modes = ("eager",) if args.eager else ("compiled",)
    if not 0 <= t0 < n_train - args.warmup - len(modes) * args.steps - 301:  # each mode runs --steps steps
        raise SystemExit(f"--t {t0} with --steps {args.steps} does not fit in n_train {n_train}")
    theta, _, u = pipeline.make_training_data(plant, seeds, n_train)
    norm = plant.normaliser
    U, TH = norm.u_to_unit(u), norm.theta_to_unit(theta)
    streams = pipeline.draw_streams(learner, seeds, n_train)
    uplant = UnitPlant(plant, limiter=learner.limiter)
    runners = {g: StepRunner(learner.step, learner.shape_key, g == "compiled", plant.device) for g in modes}
    ts = torch.arange(n_train, dtype=learner.dtype)
    check = {"next": t0}

    def run(a: int, b: int, runner: StepRunner) -> None:
        if args.steps_per_call > 1:  # fit's own loop over the samples a..b (it compiles what it has not seen)
            learner.fit(U[:, a:b], TH[:, a:b], uplant, t_offset=a, compile=True, log_every=b - a,
                        streams={k: v[:, a:b] for k, v in streams.items()}, steps_per_call=args.steps_per_call)
            runner.compiles = max(runner.compiles, learner.compiles)  # the shape keys a fit call ran
            return
        for t in range(a, b):  # fit's loop: the host-side checks between chunks, run_step's look-ahead
            if t >= check["next"]:
                check["next"] = t + max(1, learner.prepare_chunk(t, n_train - t))
            learner.run_step(runner, ts[t], U[:, t], TH[:, t], uplant, U[:, t + 1],
                             **{k: v[:, t] for k, v in streams.items()})

    c0 = time.perf_counter()
    for runner in runners.values():  # each runner's first call under a key checks every guard
        run(t0, t0 + args.warmup, runner)
    first = {g: r.compiles for g, r in runners.items()}
    print(f"{learner.name}, {n} seed(s), chunk window {getattr(learner, 'slots', '-')}: {args.warmup} first steps "
          f"(shapes: {max(first.values())}) {time.perf_counter() - c0:.1f} s")
    per = args.steps // args.blocks
    ms = {g: [] for g in runners}
    for k in range(args.blocks):
        for j, (g, runner) in enumerate(runners.items()):
            a = t0 + args.warmup + (k * len(runners) + j) * per
            c0 = time.process_time()
            run(a, a + per, runner)
            ms[g].append((time.process_time() - c0) / per * 1e3)
    for g, runner in runners.items():
        new = runner.compiles - first[g]
        label = g
        print(f"{label}: ms per step (process CPU time, {per} steps a block): {', '.join(f'{x:.3f}' for x in ms[g])}; "
              f"min {min(ms[g]):.3f}" + (f" ({new} new shape(s) in the blocks: they recompiled)" if new else "")
              )
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        a = t0 + args.warmup + args.blocks * len(runners) * per
        with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
            run(a, a + 300, next(iter(runners.values())))
        print(prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=30))


if __name__ == "__main__":
    main()
