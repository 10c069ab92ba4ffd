"""Training throughput: train_seconds and compile_seconds for each learner x n_seeds x compile
setting, each row in a fresh process through the library (vmc_torch.pipeline.train), written as
one Markdown table with the machine; optionally the same rows on another commit of the code.

    PYTHONPATH=. python scripts/bench_train.py                           # 50,000 samples, 1 and 20 seeds
    PYTHONPATH=. python scripts/bench_train.py --n-train 5000 --seeds 1,20 --learners sc --compile off,on
    PYTHONPATH=. python scripts/bench_train.py --cold --compile off,on,auto  # compiled rows on an empty inductor cache
    PYTHONPATH=. python scripts/bench_train.py --before 80a6724          # + the same rows on that commit
    PYTHONPATH=. python scripts/bench_train.py --eval                     # + evaluation: sc, 20 seeds

A step trains every seed on one sample: "us a seed-sample" = train_seconds / (n_seeds x n_train);
"x one seed": train_seconds over the same code's, learner's and compile setting's at one seed.
compile_seconds (the calls that compiled and the compiler's set-up) are apart from train_seconds.
--cold: every row that may compile runs with TORCHINDUCTOR_CACHE_DIR an empty folder of its own
(a new user's first run); otherwise the rows share the machine's cache (a compiled row runs once
first to warm it, untimed, where --warm-first is given).  --device cuda: the timings synchronise
(pipeline.train) and every step runs under torch.cuda.set_sync_debug_mode("error").  --before REF: a git worktree of REF is
made in a temporary folder and each row runs again with it first on the path (the code as it was
at REF, its entry points' GLIBC_TUNABLES included), so before and after are timed in one run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# one row, in a fresh process: the code on sys.path[0] trains and prints its figures as JSON
ROW = r"""
import json, sys, time, torch, yaml
from vmc_torch import pipeline
from vmc_torch.paths import conf_dir
a = json.loads(sys.argv[1])
torch.set_flush_denormal(True)
torch.set_num_threads(1)
camera = yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())
plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"}, camera, {}, device=a["device"])
kw = {"seeds_per_batch": a["seeds_per_batch"]} if a["seeds_per_batch"] else {}
t0 = time.perf_counter()
out = pipeline.train(plant, {"name": a["learner"]}, list(range(a["n_seeds"])), a["n_train"], workers=a["workers"],
                     compile=a["compile"], sync_check=a["device"].startswith("cuda"), **kw)
print(json.dumps({"train_seconds": out.train_seconds, "compile_seconds": out.compile_seconds,
                  "compiled": bool(out.compiled), "wall_seconds": time.perf_counter() - t0}))
"""


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_row(code: Path, args, learner: str, n_seeds: int, compile: str, cache: str | None, env_extra=None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code), **(env_extra or {})}
    if cache:
        env["TORCHINDUCTOR_CACHE_DIR"] = cache
    spec = {"device": args.device, "learner": learner, "n_seeds": n_seeds, "n_train": args.n_train,
            "workers": args.workers, "compile": compile, "seeds_per_batch": args.seeds_per_batch}
    done = subprocess.run([sys.executable, "-c", ROW, json.dumps(spec)], env=env, cwd=code, capture_output=True,
                          text=True)
    if done.returncode:
        raise SystemExit(f"row {spec} failed on {code}:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def worktree(ref: str) -> Path:
    path = Path(tempfile.mkdtemp(prefix="vmc_before_")) / "code"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), ref], check=True,
                   capture_output=True)
    return path


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-train", type=int, default=50_000)
    ap.add_argument("--seeds", default="1,20", help="n_seeds list")
    ap.add_argument("--learners", default="ksom,sc_paper,sc")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--compile", default="off,on", help="comma list of off | on | auto")
    ap.add_argument("--workers", type=int, default=0, help="CPU processes (0: one per core, at most one per batch)")
    ap.add_argument("--seeds-per-batch", type=int, default=0, help="0: the library's default")
    ap.add_argument("--cold", action="store_true", help="each row that may compile on an empty inductor cache")
    ap.add_argument("--warm-first", action="store_true", help="run each compiled row once untimed first")
    ap.add_argument("--before", default=None, help="a git ref: its code runs every row too")
    ap.add_argument("--eval", action="store_true", help="also time isolated evaluation (sc, 20 seeds)")
    ap.add_argument("--eval-test", type=int, default=20_000)
    ap.add_argument("--out", default="results/bench_train.md")
    args = ap.parse_args(argv)
    settings = {"off": "false", "on": "true", "auto": "auto"}
    codes = [("now", ROOT, None)]
    if args.before:  # the old entry points started again with this allocator setting (their malloc module)
        codes.append((f"before ({args.before})", worktree(args.before),
                      {"GLIBC_TUNABLES": "glibc.malloc.tcache_count=4096"}))
    rows, started, load = [], time.strftime("%Y-%m-%d %H:%M"), os.getloadavg()[0]
    for label, code, env in codes:
        for name in args.learners.split(","):
            for S in [int(s) for s in args.seeds.split(",")]:
                for mode in args.compile.split(","):
                    compile = settings[mode]
                    cache = tempfile.mkdtemp(prefix="vmc_cold_") if args.cold and compile != "false" else None
                    if args.warm_first and compile != "false" and not cache:
                        run_row(code, args, name, S, compile, cache, env)
                    r = run_row(code, args, name, S, compile, cache, env)
                    print(f"{label} {name} S={S} compile={mode}{' cold' if cache else ''}: train "
                          f"{r['train_seconds']:.2f} s, compile {r['compile_seconds']:.2f} s, compiled {r['compiled']}",
                          file=sys.stderr, flush=True)
                    rows.append((label, name, S, mode + (" (cold)" if cache else ""), r))
    table = ["| code | learner | n_seeds | compile | compiled | train_seconds | compile_seconds | compile + train "
             "| us a seed-sample | x one seed |", "|---|---|---|---|---|---|---|---|---|---|"]
    one = {(c, n, m): r["train_seconds"] for c, n, S, m, r in rows if S == 1}
    for c, n, S, m, r in rows:
        base = one.get((c, n, m))
        total = r["train_seconds"] + r["compile_seconds"]
        ratio = f"{r['train_seconds'] / base:.2f}" if base else ""
        table.append(f"| {c} | {n} | {S} | {m} | {r['compiled']} | {r['train_seconds']:.2f} | "
                     f"{r['compile_seconds']:.1f} | {total:.1f} | {1e6 * r['train_seconds'] / (S * args.n_train):.1f} | "
                     f"{ratio} |")
    eval_line = time_evaluation(args) if args.eval else ""
    import torch

    text = (f"# Training throughput\n\n`PYTHONPATH=. python scripts/bench_train.py {' '.join(argv or sys.argv[1:])}`"
            f"\n\n- started {started}; n_train = {args.n_train:,} samples per seed; workers = {args.workers} "
            f"(0: one per core); seeds_per_batch = {args.seeds_per_batch or 'default'}\n"
            f"- CPU: {cpu_model()}, {os.cpu_count()} cores, ISA {torch.backends.cpu.get_cpu_capability()}; "
            f"torch {torch.__version__}; python {platform.python_version()}; load average at start {load:.1f}\n\n"
            + "\n".join(table) + "\n" + eval_line)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(text)
    for label, code, _ in codes[1:]:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(code)], capture_output=True)


def time_evaluation(args) -> str:
    """sc, 20 seeds (compile=auto): isolated evaluation of n_test targets x 3 criteria x 5 fine
    steps, and tracking the ellipse (628 points) with all 20 seeds x 3 criteria at once."""
    import yaml

    from vmc_torch import pipeline
    from vmc_torch.learners import UnitPlant
    from vmc_torch.paths import conf_dir
    from vmc_torch.tasks import ellipse_points
    from vmc_torch.tracking import track_path

    camera = yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text())
    plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"}, camera, {}, device=args.device)
    out = pipeline.train(plant, {"name": "sc"}, list(range(20)), args.n_train, workers=args.workers, compile="auto")
    t0 = time.perf_counter()
    pipeline.evaluate_isolated(out.learner, plant, args.eval_test, ["la", "ma", "mc"], 5, workers=args.workers)
    isolated = time.perf_counter() - t0
    x = ellipse_points().to(device=plant.device, dtype=plant.dtype)
    t0 = time.perf_counter()
    track_path(out.learner, UnitPlant(plant, limiter=out.learner.limiter), plant.project(x), x, ["la", "ma", "mc"],
               fine_steps=1, online=True, closed=True)
    tracking = time.perf_counter() - t0
    return (f"\nEvaluation: sc, 20 seeds trained on {args.n_train:,} samples; isolated "
            f"(pipeline.evaluate_isolated) {args.eval_test:,} targets x 3 criteria x 5 fine steps: **{isolated:.1f} s**; "
            f"tracking the ellipse (vmc_torch.tracking.track_path, 628 points, 1 fine step, online) "
            f"20 seeds x 3 criteria: **{tracking:.1f} s**\n")


if __name__ == "__main__":
    main()
