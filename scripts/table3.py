"""Table III side by side: the paper's figures and ours, from results.json files.

    python scripts/table3.py RUN_DIR [RUN_DIR ...] [--step 1] [--markdown]

Each RUN_DIR holds a results.json from `python -m vmc_torch.train ... n_seeds=20` (or from
`python -m vmc_torch.evaluate` on such a run's checkpoint).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

# Table III of the paper: mean Cartesian error (mm), image error (px), angle norm (normalised)
PAPER = {("ksom", None): (24.93, 7.87, 1.54), ("sc", "la"): (3.83, 1.22, 0.83),
         ("sc", "ma"): (3.0, 0.95, 0.76), ("sc", "mc"): (18.67, 6.33, 1.38)}


def rows(run_dir: Path, step: int):
    r = json.loads((run_dir / "results.json").read_text())
    model = r["model"]
    iso = r["tasks"]["isolated"]
    sub = r.get("subclusters")
    train = Path(r.get("checkpoint", "")).parent / "results.json"  # an evaluate run: its training run
    if sub is None and train.is_file():
        sub = json.loads(train.read_text()).get("subclusters")
    for crit, rep in iso.items():
        if model == "ksom" and crit != "la":
            continue  # one answer per target: the criteria coincide
        k = min(step, len(rep["cartesian_mm_by_step"]) - 1)
        # the paper's rows: its standard SOM, and its SC scheme for sc and sc_paper (none for ibvs)
        paper = PAPER.get(("ksom", None) if model == "ksom" else ("sc", crit) if model.startswith("sc") else None)
        mm = rep["cartesian_mm"] if k == rep.get("report_step", 1) else None
        yield {
            "scheme": "Standard SOM (ksom)" if model == "ksom" else f"{model} + {crit.upper()}",
            "paper_mm": paper[0] if paper else None,
            "mm_mean": rep["cartesian_mm_by_step"][k],
            "mm_median": rep["cartesian_mm_median_by_step"][k],
            "mm_p99": mm["p99"] if mm else None,
            "mm_std_over_seeds": mm["std_over_seeds"] if mm else None,
            "paper_px": paper[1] if paper else None,
            "px_mean": rep["pixel_by_step"][k] if "pixel_by_step" in rep else None,
            "paper_angle": paper[2] if paper else None,
            "angle_norm": rep["angle_norm"]["mean"],
            "limit_violations": rep["limit_violations"],
            "subclusters": f"{sub['min']}-{sub['max']} (median {sub['median']:g})" if sub else "-",
            "n_seeds": r["n_seeds"],
            "mm_by_step": rep["cartesian_mm_by_step"],
            "median_by_step": rep["cartesian_mm_median_by_step"],
        }


def fmt(v, p=2):
    return "-" if v is None else (f"{v:.{p}f}" if isinstance(v, float) else str(v))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--step", type=int, default=1, help="fine steps after the coarse move (Table III: 1)")
    args = ap.parse_args()
    print("| scheme | paper mm | mean mm | median mm | p99 mm | std over seeds mm | paper px | mean px "
          "| paper angle norm | angle norm | limit violations | sub-clusters | seeds |")
    print("|" + "---|" * 13)
    all_rows = [row for run in args.runs for row in rows(run, args.step)]
    for r in all_rows:
        print(f"| {r['scheme']} | {fmt(r['paper_mm'])} | {fmt(r['mm_mean'])} | {fmt(r['mm_median'])} | "
              f"{fmt(r['mm_p99'])} | {fmt(r['mm_std_over_seeds'])} | {fmt(r['paper_px'])} | {fmt(r['px_mean'])} | "
              f"{fmt(r['paper_angle'])} | {fmt(r['angle_norm'])} | {fmt(r['limit_violations'], 4)} | "
              f"{r['subclusters']} | {r['n_seeds']} |")
    print("\nmean (median) Cartesian error in mm by fine step (0 = coarse):\n")
    steps = max(len(r["mm_by_step"]) for r in all_rows)
    print("| scheme | " + " | ".join(str(k) for k in range(steps)) + " |")
    print("|" + "---|" * (steps + 1))
    for r in all_rows:
        print(f"| {r['scheme']} | " + " | ".join(f"{m:.2f} ({d:.2f})" for m, d in zip(r["mm_by_step"], r["median_by_step"])) + " |")


if __name__ == "__main__":
    main()
