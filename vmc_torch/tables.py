"""Tables of the paper's experiments from results.json files (`python -m vmc_torch.aggregate --table`).

    table3    Table III side by side with the paper's figures, and the error by fine step
    ablation  one row per LABEL=RUN_DIR: error after 1 / 3 / 5 fine steps, p99, limit violations,
              robot moves per training sample and per query

A RUN_DIR holds a results.json of `python -m vmc_torch.train` or of `python -m vmc_torch.evaluate`
(on a trained checkpoint: its training run's results.json, next to the checkpoint, gives the
sub-clusters and the moves per training sample).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import List, Sequence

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


def table3_markdown(run_dirs: Sequence[Path], step: int = 1) -> str:
    """Table III side by side with the paper (and the error by fine step), from the runs' results.json."""
    all_rows = [row for run in run_dirs for row in rows(Path(run), step)]
    out: List[str] = []
    out.append("| scheme | paper mm | mean mm | median mm | p99 mm | std over seeds mm | paper px | mean px "
               "| paper angle norm | angle norm | limit violations | sub-clusters | seeds |")
    out.append("|" + "---|" * 13)
    for r in all_rows:
        out.append(f"| {r['scheme']} | {fmt(r['paper_mm'])} | {fmt(r['mm_mean'])} | {fmt(r['mm_median'])} | "
                   f"{fmt(r['mm_p99'])} | {fmt(r['mm_std_over_seeds'])} | {fmt(r['paper_px'])} | {fmt(r['px_mean'])} | "
                   f"{fmt(r['paper_angle'])} | {fmt(r['angle_norm'])} | {fmt(r['limit_violations'], 4)} | "
              f"{r['subclusters']} | {r['n_seeds']} |")
    out.append("")
    out.append("mean (median) Cartesian error in mm by fine step (0 = coarse):")
    out.append("")
    steps = max(len(r["mm_by_step"]) for r in all_rows)
    out.append("| scheme | " + " | ".join(str(k) for k in range(steps)) + " |")
    out.append("|" + "---|" * (steps + 1))
    for r in all_rows:
        out.append(f"| {r['scheme']} | " + " | ".join(f"{m:.2f} ({d:.2f})" for m, d in zip(r["mm_by_step"], r["median_by_step"])) + " |")
    return "\n".join(out) + "\n"


def moves_per_sample(r: dict) -> float:
    if "robot_moves_per_sample" in r:
        return r["robot_moves_per_sample"]
    train = Path(r.get("checkpoint", "")).parent / "results.json"
    return json.loads(train.read_text()).get("robot_moves_per_sample", float("nan")) if train.is_file() else float("nan")


def ablation_markdown(labelled_runs: Sequence[str], step: int = 1) -> str:
    """The ablation table (which change buys how much, and its robot moves) from LABEL=RUN_DIR items."""
    out: List[str] = []
    crits = ("la", "ma", "mc")
    steps = (step, 3, 5)
    out.append("| variant | " + " | ".join(f"{c.upper()} mean mm (step {k})" for k in steps for c in crits)
               + " | MA p99 mm (step 1) | limit violations (max) | robot moves / training sample | robot moves / query (MA) |")
    out.append("|" + "---|" * (1 + 3 * len(steps) + 4))
    for item in labelled_runs:
        label, run = item.split("=", 1)
        r = json.loads((Path(run) / "results.json").read_text())
        iso = r["tasks"]["isolated"]
        at = lambda c, k: iso[c]["cartesian_mm_by_step"][min(k, len(iso[c]["cartesian_mm_by_step"]) - 1)]
        cells = [f"{at(c, k):.2f}" for k in steps for c in crits]
        viol = max(iso[c]["limit_violations"] for c in crits)
        p99 = iso["ma"]["cartesian_mm"]["p99"] if iso["ma"].get("report_step", 1) == step else float("nan")
        out.append(f"| {label} | " + " | ".join(cells) + f" | {p99:.1f} | {viol:.4f} | "
                   f"{moves_per_sample(r):.1f} | {iso['ma'].get('robot_moves_per_query', float('nan')):.1f} |")
    return "\n".join(out) + "\n"


TABLES = {"table3": table3_markdown, "ablation": ablation_markdown}

__all__ = ["TABLES", "table3_markdown", "ablation_markdown"]
