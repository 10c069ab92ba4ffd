"""Side-by-side train_seconds of two source trees in one invocation (alternating runs, so both
see the same load): `python scripts/investigations/bench_vs.py BASE_TREE NEW_TREE --n-train 5000`.
Each run is a fresh `python -c` with PYTHONPATH=<tree> calling vmc_torch.pipeline.train."""
import argparse
import json
import statistics
import subprocess
import sys

RUN = r'''
import json, os, sys, torch, yaml
from vmc_torch import pipeline
from vmc_torch.paths import conf_dir
name, S, n, comp = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "1"
torch.set_num_threads(1 if S <= 2 else os.cpu_count()); torch.set_flush_denormal(True)
plant = pipeline.make_plant({"urdf": "powercube.urdf", "end_link": "tool"},
                            yaml.safe_load((conf_dir() / "camera" / "default.yaml").read_text()), {})
kw = {"compile": True} if comp else {}
r = pipeline.train(plant, {"name": name}, list(range(S)), n, **kw)
print(json.dumps({"train_seconds": r.train_seconds, "compile_seconds": getattr(r, "compile_seconds", 0.0)}))
'''


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("trees", nargs="+", help="label=path (PYTHONPATH) [label=path ...]")
    ap.add_argument("--n-train", type=int, default=5000)
    ap.add_argument("--learners", default="ksom,sc_paper,sc")
    ap.add_argument("--seeds", default="1,20")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    trees = [t.split("=", 1) for t in args.trees]
    res = {}
    for rep in range(args.repeat):
        for name in args.learners.split(","):
            for S in map(int, args.seeds.split(",")):
                for label, path in trees:
                    comp = "1" if label.endswith("+compile") else "0"
                    out = subprocess.run([sys.executable, "-c", RUN, name, str(S), str(args.n_train), comp],
                                         env={"PYTHONPATH": path, "PATH": "/usr/bin:/bin"}, capture_output=True,
                                         text=True, cwd=path)
                    if out.returncode:
                        print(out.stderr[-2000:], file=sys.stderr)
                        continue
                    d = json.loads(out.stdout.strip().splitlines()[-1])
                    res.setdefault((name, S, label), []).append(d)
                    print(f"rep {rep} {name} S={S} {label}: {d}", file=sys.stderr, flush=True)
    print(f"n_train = {args.n_train}, {args.repeat} alternating runs each\n")
    print("| learner | n_seeds | tree | train_seconds min | median | compile_seconds |\n|---|---|---|---|---|---|")
    for (name, S, label), ds in res.items():
        tr = [d["train_seconds"] for d in ds]
        print(f"| {name} | {S} | {label} | {min(tr):.2f} | {statistics.median(tr):.2f} | "
              f"{max(d['compile_seconds'] for d in ds):.1f} |")


if __name__ == "__main__":
    main()
