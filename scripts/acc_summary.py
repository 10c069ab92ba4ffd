"""One line per run: one-fine-step Cartesian error (mean / median / p99, mm) per criterion, limit
violations, the 3-fine-step mean, robot moves per training sample and per query, training time.

    python scripts/acc_summary.py LABEL=RUN_DIR [LABEL=RUN_DIR ...] [--md]
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from ablation_table import moves_per_sample  # noqa: E402


def main():
    args = [a for a in sys.argv[1:] if a != "--md"]
    md = "--md" in sys.argv
    crits = ("la", "ma", "mc")
    head = ["variant"] + [f"{c.upper()} mean / median / p99 mm" for c in crits] + [
        "limit viol.", "max mean after 3 fine", "moves / sample", "moves / query (LA)", "train s"]
    if md:
        print("| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
    for item in args:
        label, run = item.split("=", 1) if "=" in item else (Path(item).name, item)
        r = json.loads((Path(run) / "results.json").read_text())
        iso = r["tasks"]["isolated"]
        cells = [label]
        for c in crits:
            m = iso[c]["cartesian_mm"]
            cells.append(f"{m['mean']:.2f} / {m['median']:.2f} / {m['p99']:.1f}")
        cells.append(f"{max(iso[c]['limit_violations'] for c in crits):.4f}")
        by = [iso[c]["cartesian_mm_by_step"] for c in crits]
        cells.append(f"{max(b[min(3, len(b) - 1)] for b in by):.3f}")
        cells.append(f"{moves_per_sample(r):.1f}")
        cells.append(f"{iso['la'].get('robot_moves_per_query', float('nan')):.2f}")
        ts = r.get("train_seconds")
        cells.append(f"{ts:.0f}" if ts else "-")
        print(("| " + " | ".join(cells) + " |") if md else "  ".join(cells))


if __name__ == "__main__":
    main()
