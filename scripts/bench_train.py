"""Training throughput: train_seconds and steps/s for each learner x n_seeds x device x compile,
through the library (vmc_torch.pipeline.train), written as one Markdown table with the machine.

    PYTHONPATH=. python scripts/bench_train.py                      # 50,000 samples, 1/20/100 seeds
    PYTHONPATH=. python scripts/bench_train.py --n-train 5000 --seeds 1,20 --learners sc
    PYTHONPATH=. python scripts/bench_train.py --eval                # + evaluation: sc, 20 seeds, isolated 20,000 x 3 x 5 and the ellipse

A step trains every seed on one sample: steps/s = n_train / train_seconds, seed-steps/s = S x that;
"x one seed": train_seconds (min) over the same learner's at one seed, on the same device and
compile setting.  compile_seconds (torch.compile's; kept across runs by the step store, or by
inductor's FX graph cache where the store is off) are apart from train_seconds.  Every configuration
runs --repeat times in this one invocation, so the rows compare under the same load; the table gives
min and median.  On a GPU (cuda in --devices) 1,000 seeds are added, timings are synchronised
(pipeline.train) and every step runs under torch.cuda.set_sync_debug_mode("error") (a host sync
inside a step fails the run).  It starts as the entry points do, with their allocator setting
(vmc_torch.malloc; VMC_TORCH_MALLOC=default: without), and the machine line says which.
"""
from __future__ import annotations

if __name__ == "__main__":  # first, before torch: as the entry points start (vmc_torch.malloc)
    from vmc_torch.malloc import restart_tuned

    restart_tuned()

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from vmc_torch import pipeline
from vmc_torch.learners.compiled import PRECOMPILE_ENV


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine(devices) -> str:
    lines = [f"- CPU: {cpu_model()}, {os.cpu_count()} cores; torch {torch.__version__}; "
             f"python {platform.python_version()}; load average at start {os.getloadavg()[0]:.1f}; "
             f"GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '') or '(none)'}; "
             f"{PRECOMPILE_ENV}={os.environ.get(PRECOMPILE_ENV, '') or '(unset: the step store on)'}"]
    if "cuda" in devices and torch.cuda.is_available():
        lines.append(f"- GPU: {torch.cuda.get_device_name()}")
    else:
        lines.append("- GPU: none here (cuda rows are left to this script on a machine with one)")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-train", type=int, default=50_000)
    ap.add_argument("--seeds", default="1,20,100", help="n_seeds list (cuda adds 1000)")
    ap.add_argument("--learners", default="ksom,sc_paper,sc")
    ap.add_argument("--devices", default="cuda,cpu" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--compile", default="off,on", help="off,on | off | on")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--workers", type=int, default=0, help="CPU processes (0: pipeline's auto sharding)")
    ap.add_argument("--steps-per-call", type=int, default=0,
                    help="compiled steps per call of one graph below 8 seeds a process (0: the default)")
    ap.add_argument("--eval", action="store_true", help="also time isolated evaluation (sc, 20 seeds)")
    ap.add_argument("--eval-test", type=int, default=20_000)
    ap.add_argument("--out", default="results/bench_train.md")
    args = ap.parse_args(argv)
    devices = args.devices.split(",")
    learners = args.learners.split(",")
    seeds_list = [int(s) for s in args.seeds.split(",")]
    modes = [m == "on" for m in args.compile.split(",")]
    rows = []
    started = time.strftime("%Y-%m-%d %H:%M")
    for dev in devices:
        plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"},
                                    _camera(), {}, device=dev, dtype=torch.float32)
        ns = seeds_list + ([1000] if dev.startswith("cuda") and 1000 not in seeds_list else [])
        for name in learners:
            for S in ns:
                for comp in modes:
                    runs = []
                    # as the train entry point (threads=0): one thread for up to 2 seeds, else every
                    # core (a sharded run's workers take one each)
                    torch.set_num_threads(1 if S <= 2 else os.cpu_count() or 1)
                    torch.set_flush_denormal(True)
                    for r in range(args.repeat):
                        out = pipeline.train(plant, {"name": name}, list(range(S)), args.n_train,
                                             workers=args.workers, compile="true" if comp else "false",
                                             sync_check=dev.startswith("cuda"), steps_per_call=args.steps_per_call)
                        runs.append((out.train_seconds, out.compile_seconds))
                        print(f"{dev} {name} S={S} compile={'on' if comp else 'off'} run {r}: "
                              f"train {out.train_seconds:.2f} s, compile {out.compile_seconds:.2f} s",
                              file=sys.stderr, flush=True)
                    tr = [x[0] for x in runs]
                    rows.append((dev, name, S, "on" if comp else "off", min(tr), statistics.median(tr),
                                 max(x[1] for x in runs), len(runs)))
    eval_line = ""
    if args.eval:
        eval_line = time_evaluation(devices[-1], args.n_train, args.eval_test, args.workers)
        print(eval_line, file=sys.stderr)
    table = ["| device | learner | n_seeds | compile | train_seconds min | median | steps/s | seed-steps/s | "
             "us a seed-sample | x one seed | compile_seconds |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    one_seed = {(dev, name, comp): lo for dev, name, S, comp, lo, *_ in rows if S == 1}
    for dev, name, S, comp, lo, med, cs, k in rows:
        base = one_seed.get((dev, name, comp))  # the same learner, device and compile at one seed
        ratio = f"{lo / base:.2f}" if base else ""
        table.append(f"| {dev} | {name} | {S} | {comp} | {lo:.2f} | {med:.2f} | {args.n_train / lo:,.0f} | "
                     f"{S * args.n_train / lo:,.0f} | {1e6 * lo / (S * args.n_train):.1f} | {ratio} | {cs:.1f} |")
    text = (f"# Training throughput\n\n`PYTHONPATH=. python scripts/bench_train.py {' '.join(argv or sys.argv[1:])}`"
            f" ({started}); n_train = {args.n_train:,} samples per seed, {args.repeat} run(s) per row "
            f"(min / median of train_seconds), workers = {args.workers} (0: one process per core for more "
            f"than 2 seeds on a CPU).\n\n{machine(devices)}\n\n" + "\n".join(table) + "\n" + eval_line +
            "\ncompile_seconds: the calls that compiled (first call per shape) and the compiler's set-up, apart from "
            "train_seconds; "
            "the step store keeps each shape key's traced and compiled step across runs (a later run loads it), "
            "inductor's FX graph cache its kernels where the store is off (a warm cache pays tracing and loading).\n")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)


def time_evaluation(dev: str, n_train: int, n_test: int, workers: int) -> str:
    """sc, 20 seeds (compile=auto): isolated evaluation of n_test targets x 3 criteria x 5 fine
    steps, and tracking the ellipse (628 points) with all 20 seeds x 3 criteria at once."""
    from vmc_torch.learners import UnitPlant
    from vmc_torch.tasks import ellipse_points
    from vmc_torch.tracking import track_path

    plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"}, _camera(), {}, device=dev)
    out = pipeline.train(plant, {"name": "sc"}, list(range(20)), n_train, workers=workers, compile="auto")
    sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)
    torch.set_num_threads(os.cpu_count() or 1)  # as the entry points (threads=0) for more than 2 seeds
    t0 = time.perf_counter()
    pipeline.evaluate_isolated(out.learner, plant, n_test, ["la", "ma", "mc"], 5, workers=workers)
    sync()
    isolated = time.perf_counter() - t0
    x = ellipse_points().to(device=plant.device, dtype=plant.dtype)
    t0 = time.perf_counter()
    track_path(out.learner, UnitPlant(plant, limiter=out.learner.limiter), plant.project(x), x, ["la", "ma", "mc"],
               fine_steps=1, online=True, closed=True)
    sync()
    tracking = time.perf_counter() - t0
    return (f"\nEvaluation ({dev}, torch threads {torch.get_num_threads()}): sc, 20 seeds trained on {n_train:,} samples; "
            f"isolated (pipeline.evaluate_isolated) {n_test:,} targets x 3 criteria x 5 fine steps: **{isolated:.1f} s**; "
            f"tracking the ellipse (vmc_torch.tracking.track_path, 628 points, 1 fine step, online) "
            f"20 seeds x 3 criteria: **{tracking:.1f} s**\n")


def _camera():
    import yaml

    from vmc_torch.paths import conf_dir

    return yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())


if __name__ == "__main__":
    main()
