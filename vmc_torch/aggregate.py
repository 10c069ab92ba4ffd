"""`python -m vmc_torch.aggregate DIR [DIR ...] [--out DIR]`: gather every results.json under the
given run or sweep directories into aggregate.md and aggregate.csv (in --out, default the first DIR).

One row per model x task x criterion (the CSV also per fine step) and per value of the overrides
that differ between runs (read from each run's .hydra/overrides.yaml; the seed is what is
averaged over), with mean and std over every seed of every run and the number of runs. Runs of
different plants or protocols (n_train, n_test, fine steps) are never averaged together: they
are separate rows, and the columns say why.

`--table table3 RUN_DIR...` or `--table ablation LABEL=RUN_DIR...` prints one of the paper's
tables from the runs instead (vmc_torch.tables).
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path
from typing import Dict, List, Sequence

from .checkpoint import atomic_path, write_atomic

PROTOCOL = ("plant", "n_train", "n_test")  # results.json keys that must agree to be averaged
IGNORED = ("seed", "n_seeds", "workers", "threads", "checkpoint")  # averaged over, or no effect on results


def find_runs(dirs: Sequence[Path]) -> List[Dict]:
    """Every results.json under dirs -> [{dir, results, overrides {key: value}}]."""
    runs = []
    for d in dirs:
        if not d.is_dir():
            raise SystemExit(f"error: {str(d)!r} is not a directory")
        for path in sorted(d.rglob("results.json")):
            try:
                results = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as err:
                raise SystemExit(f"error: {path}: not a results.json ({err})")
            runs.append({"dir": path.parent, "results": results, "overrides": read_overrides(path.parent)})
    return runs


def read_overrides(run_dir: Path) -> Dict[str, str]:
    """The command-line overrides of a Hydra run ({} for a run without .hydra/overrides.yaml)."""
    import yaml

    path = run_dir / ".hydra" / "overrides.yaml"
    if not path.is_file():
        return {}
    out = {}
    for item in yaml.safe_load(path.read_text()) or []:
        key, _, value = str(item).lstrip("+~").partition("=")
        if not key.startswith("hydra.") and key not in IGNORED:
            out[key] = value
    return out


def differing(runs: Sequence[Dict]) -> List[str]:
    """Override keys whose value is not the same in every run (absent counts as a value)."""
    keys = sorted({k for r in runs for k in r["overrides"]})
    return [k for k in keys if len({r["overrides"].get(k, "") for r in runs}) > 1]


def rows(runs: Sequence[Dict]) -> tuple:
    """-> (group columns, rows): one row per group of runs that may be averaged, per task and
    criterion; each row has the pooled per-seed statistics."""
    varying = differing(runs)
    cols = ["model", "task", "criterion"] + [f"override {k}" for k in varying] + list(PROTOCOL)
    groups = defaultdict(list)
    for r in runs:
        res = r["results"]
        for task, crits in res.get("tasks", {}).items():
            for crit, block in crits.items():
                key = (res.get("model"), task, crit) + tuple(r["overrides"].get(k, "") for k in varying) \
                    + tuple(res.get(k, "") for k in PROTOCOL)
                groups[key].append((r, block))
    out = []
    for key, members in sorted(groups.items(), key=lambda kv: tuple(map(str, kv[0]))):
        per_seed = [v for _, b in members for v in b["cartesian_mm"]["per_seed"]]
        px = [v for _, b in members for v in b["pixel"]["per_seed"]]
        by_step = [b.get("cartesian_mm_by_step", []) for _, b in members]
        n = [len(b["cartesian_mm"]["per_seed"]) for _, b in members]
        steps = min(len(s) for s in by_step) if by_step else 0
        out.append({**dict(zip(cols, key)), "runs": len(members), "seeds": len(per_seed),
                    "mm_mean": _mean(per_seed), "mm_std": _std(per_seed), "px_mean": _mean(px),
                    "mm_median_mean": _mean([b["cartesian_mm"]["median"] for _, b in members]),
                    "limit_violations": _mean([b.get("limit_violations", float("nan")) for _, b in members]),
                    "report_step": members[0][1].get("report_step", ""),
                    # weighted by each run's seeds: the mean over every seed and target
                    "mm_by_step": [sum(s[k] * w for s, w in zip(by_step, n)) / sum(n) for k in range(steps)]})
    return cols, out


def _mean(v):
    return sum(v) / len(v) if v else float("nan")


def _std(v):
    if len(v) < 2:
        return 0.0
    m = _mean(v)
    return math.sqrt(sum((x - m) ** 2 for x in v) / len(v))


def write(out_dir: Path, cols: List[str], table: List[Dict], n_runs: int, dirs: Sequence[Path]) -> None:
    stats = ["runs", "seeds", "mm_mean", "mm_std", "mm_median_mean", "px_mean", "limit_violations", "report_step"]
    with atomic_path(out_dir / "aggregate.csv") as tmp, tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols + ["step", "mm_mean_at_step"] + stats)
        for r in table:
            for k, v in enumerate(r["mm_by_step"] or [float("nan")]):
                w.writerow([r[c] for c in cols] + [k, f"{v:.6g}"] + [_fmt(r[s], 6) for s in stats])
    head = cols + ["runs", "seeds", "mean mm (report step)", "std over seeds mm", "median mm (mean over runs)",
                   "mean px", "limit violations", "mean mm by step (0 = coarse)"]
    lines = [f"# Aggregate of {n_runs} runs", "", "`python -m vmc_torch.aggregate " + " ".join(map(str, dirs)) + "`", "",
             "Mean and std are over every seed of every run in the row; runs whose plant fingerprint or protocol "
             "(n_train, n_test) differ are separate rows.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table:
        cells = [str(r[c]) for c in cols] + [str(r["runs"]), str(r["seeds"]), _fmt(r["mm_mean"]), _fmt(r["mm_std"]),
                                             _fmt(r["mm_median_mean"]), _fmt(r["px_mean"]),
                                             _fmt(r["limit_violations"], 4), " / ".join(_fmt(v) for v in r["mm_by_step"])]
        lines.append("| " + " | ".join(cells) + " |")
    write_atomic(out_dir / "aggregate.md", "\n".join(lines) + "\n")


def _fmt(v, nd=2):
    return f"{v:.{nd}f}" if isinstance(v, float) else str(v)


def main(argv=None) -> None:
    from .tables import TABLES

    p = argparse.ArgumentParser(prog="python -m vmc_torch.aggregate", description=__doc__.splitlines()[0])
    p.add_argument("dirs", nargs="+", type=Path, help="run or sweep directories (searched recursively)")
    p.add_argument("--out", type=Path, default=None, help="where aggregate.md / .csv go (default: the first DIR)")
    p.add_argument("--table", choices=sorted(TABLES), default=None,
                   help="print one of the paper's tables instead (vmc_torch.tables): table3 RUN_DIR..., "
                        "ablation LABEL=RUN_DIR... (Markdown on stdout)")
    p.add_argument("--step", type=int, default=1, help="--table: fine steps after the coarse move (Table III: 1)")
    args = p.parse_args(argv)
    if args.table:
        text = TABLES[args.table]([str(d) for d in args.dirs], args.step)
        print(text, end="")
        return
    runs = find_runs(args.dirs)
    if not runs:
        print(f"error: no results.json under {', '.join(map(str, args.dirs))}", file=sys.stderr)
        sys.exit(2)
    cols, table = rows(runs)
    out = args.out or args.dirs[0]
    out.mkdir(parents=True, exist_ok=True)
    write(out, cols, table, len(runs), args.dirs)
    print((out / "aggregate.md").read_text())
    print(f"wrote {out / 'aggregate.md'} and {out / 'aggregate.csv'}")


if __name__ == "__main__":
    main()
