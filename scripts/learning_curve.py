"""Table and plot of scripts/learning_curve.sh: one fine step mean / median / p99 (mm) per
criterion against n_train, for every MODEL_N run directory under OUT.

    python scripts/learning_curve.py OUT [--md FILE] [--png FILE]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

CRITS = ("la", "ma", "mc")


def collect(out: Path):
    rows = []
    for res in sorted(out.glob("*_*/results.json")):
        r = json.loads(res.read_text())
        iso = r["tasks"]["isolated"]
        rows.append({"model": r["model"], "n": r["n_train"], "train_s": r.get("train_seconds", float("nan")),
                     "moves": r.get("robot_moves_per_sample", float("nan")),
                     "viol": max(iso[c]["limit_violations"] for c in CRITS),
                     **{c: iso[c]["cartesian_mm"] for c in CRITS}})
    return sorted(rows, key=lambda x: (x["model"], x["n"]))


def table(rows) -> str:
    lines = ["| model | n_train | " + " | ".join(f"{c.upper()} mean / median / p99 mm" for c in CRITS)
             + " | limit violations | robot moves / sample | train s |", "|" + "---|" * 8]
    for x in rows:
        cells = [f"{x[c]['mean']:.2f} / {x[c]['median']:.2f} / {x[c]['p99']:.1f}" for c in CRITS]
        lines.append(f"| {x['model']} | {x['n']:,} | " + " | ".join(cells)
                     + f" | {x['viol']:.4f} | {x['moves']:.1f} | {x['train_s']:.0f} |")
    return "\n".join(lines) + "\n"


def plot(rows, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=True)
    for ax, c in zip(axes, CRITS):
        for model, colour in (("sc", "C0"), ("sc_paper", "C1")):
            xs = [x for x in rows if x["model"] == model]
            if not xs:
                continue
            n = [x["n"] for x in xs]
            for stat, style in (("mean", "-o"), ("median", "--s"), ("p99", ":^")):
                ax.plot(n, [x[c][stat] for x in xs], style, color=colour, label=f"{model} {stat}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(f"{c.upper()}: coarse + one fine step")
        ax.set_xlabel("training samples")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("Cartesian error (mm)")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def header() -> str:
    """The page's opening: the command, the machine and the date."""
    import datetime
    import os
    import platform

    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return ("# One fine step against the amount of data\n\n```bash\nbash scripts/learning_curve.sh\n```\n\n"
            f"Machine: {cpu}, {os.cpu_count()} cores. Date: {datetime.date.today().isoformat()}. One fine step "
            "(Table III's measure), 2 seeds, 5,000 test targets.\n\n![learning curve](learning_curve.png)\n\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--md", type=Path)
    ap.add_argument("--png", type=Path)
    args = ap.parse_args()
    rows = collect(args.out)
    text = table(rows)
    print(text)
    if args.md:
        args.md.parent.mkdir(parents=True, exist_ok=True)
        args.md.write_text(header() + text)
    if args.png:
        plot(rows, args.png)


if __name__ == "__main__":
    main()
