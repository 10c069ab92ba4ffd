"""Ablation table for `model=sc`: which change buys how much, and what it costs a real robot.

    python scripts/ablation_table.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--step 1]

Each RUN_DIR holds a results.json of `python -m vmc_torch.train` (see README for the commands).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    ap.add_argument("--step", type=int, default=1)
    args = ap.parse_args()
    crits = ("la", "ma", "mc")
    print("| variant | " + " | ".join(f"{c.upper()} mean mm (step {args.step})" for c in crits)
          + " | " + " | ".join(f"{c.upper()} mean mm (step 3)" for c in crits)
          + " | MA p99 mm | limit violations (max) | robot moves / training sample | robot moves / query (MA) |")
    print("|" + "---|" * 11)
    for item in args.runs:
        label, run = item.split("=", 1)
        r = json.loads((Path(run) / "results.json").read_text())
        iso = r["tasks"]["isolated"]
        at = lambda c, k: iso[c]["cartesian_mm_by_step"][min(k, len(iso[c]["cartesian_mm_by_step"]) - 1)]
        cells = [f"{at(c, args.step):.2f}" for c in crits] + [f"{at(c, 3):.2f}" for c in crits]
        viol = max(iso[c]["limit_violations"] for c in crits)
        p99 = iso["ma"]["cartesian_mm"]["p99"] if iso["ma"].get("report_step", 1) == args.step else float("nan")
        print(f"| {label} | " + " | ".join(cells) + f" | {p99:.1f} | {viol:.4f} | "
              f"{r.get('robot_moves_per_sample', float('nan')):.1f} | {iso['ma'].get('robot_moves_per_query', float('nan')):.1f} |")


if __name__ == "__main__":
    main()
