"""Ablation table for `model=sc`: which change buys how much, and what it costs a real robot.

    python scripts/ablation_table.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--step 1]

Each RUN_DIR holds a results.json of `python -m vmc_torch.train` or of `python -m vmc_torch.evaluate`
(test-time options, `reach.<option>=VALUE`, on a trained checkpoint: its training run's
results.json, next to the checkpoint, gives the moves per training sample). See README.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def moves_per_sample(r: dict) -> float:
    if "robot_moves_per_sample" in r:
        return r["robot_moves_per_sample"]
    train = Path(r.get("checkpoint", "")).parent / "results.json"
    return json.loads(train.read_text()).get("robot_moves_per_sample", float("nan")) if train.is_file() else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    ap.add_argument("--step", type=int, default=1)
    args = ap.parse_args()
    crits = ("la", "ma", "mc")
    steps = (args.step, 3, 5)
    print("| variant | " + " | ".join(f"{c.upper()} mean mm (step {k})" for k in steps for c in crits)
          + " | MA p99 mm (step 1) | limit violations (max) | robot moves / training sample | robot moves / query (MA) |")
    print("|" + "---|" * (1 + 3 * len(steps) + 4))
    for item in args.runs:
        label, run = item.split("=", 1)
        r = json.loads((Path(run) / "results.json").read_text())
        iso = r["tasks"]["isolated"]
        at = lambda c, k: iso[c]["cartesian_mm_by_step"][min(k, len(iso[c]["cartesian_mm_by_step"]) - 1)]
        cells = [f"{at(c, k):.2f}" for k in steps for c in crits]
        viol = max(iso[c]["limit_violations"] for c in crits)
        p99 = iso["ma"]["cartesian_mm"]["p99"] if iso["ma"].get("report_step", 1) == args.step else float("nan")
        print(f"| {label} | " + " | ".join(cells) + f" | {p99:.1f} | {viol:.4f} | "
              f"{moves_per_sample(r):.1f} | {iso['ma'].get('robot_moves_per_query', float('nan')):.1f} |")


if __name__ == "__main__":
    main()
