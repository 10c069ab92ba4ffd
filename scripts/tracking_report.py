"""Tables IV and V (line and ellipse tracking, §5.3.2-5.3.3) and the five-lap ellipse, as
REPORT.md-ready markdown, with Figs. 14-16 as PNGs under results/.

  python scripts/tracking_report.py --sc CKPT [--sc-paper CKPT] [--out DIR] [--results results]

Runs `python -m vmc_torch.evaluate` for each row (fine_steps=1, online=true, every criterion in
one pass) and recomputes each mean Cartesian error from the trajectory CSV with the plant's forward
kinematics (the `mm (CSV)` column). Rows: the paper; sc's tracking mode (the default), the same
with J from Broyden alone (no probes), sc with the paper's protocol (a full reach per point, with
and without Eqs. (32)-(33)); sc_paper with the paper's protocol (the reproduction).
"""
from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

NOTES = """Regenerate: `bash scripts/tracking_report.sh SC_CKPT SC_PAPER_CKPT` (4-seed checkpoints, 50,000 samples;
every row `python -m vmc_torch.evaluate checkpoint=... task=line|ellipse fine_steps=1 online=true`, all criteria
and seeds in one pass). `mm (CSV)` is recomputed from trajectory_<task>_<crit>.csv with the plant's forward
kinematics. Joint steps are between consecutive points (the first point excluded), max over seeds and joints.
Tracking moves per point: the move from where the arm is and one fine move (2), plus 6 joint probes every
4 points (1.5); `J by Broyden only` (tracking.probe_every=0) makes 2. The reach-per-point rows are chaotic:
float rounding (batching criteria together vs one at a time) moves their means by tenths of a mm.
"""

PAPER = {"line": {"la": (2.91, 0.75), "ma": (2.70, 0.63), "mc": (34.78, 9.74)},
         "ellipse": {"la": (1.44, 0.42), "ma": (1.28, 0.42), "mc": (22.78, 6.82)}}


def evaluate(ckpt: str, out: Path, *args: str) -> dict:
    cmd = [sys.executable, "-m", "vmc_torch.evaluate", f"checkpoint={ckpt}", "fine_steps=1", "online=true",
           f"hydra.run.dir={out}", *args]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        sys.exit(f"failed: {' '.join(cmd)}\n{proc.stderr[-2000:]}")
    return json.loads((out / "results.json").read_text())


def csv_mm(path: Path, plant) -> float:
    """Mean ||FK(theta) - target|| (mm) over the rows of a trajectory CSV."""
    rows = list(csv.DictReader(path.open()))
    th = torch.tensor([[float(r[f"theta{j}"]) for j in range(1, 7)] for r in rows], dtype=torch.float64)
    x = torch.tensor([[float(r[k]) for k in ("target_x", "target_y", "target_z")] for r in rows], dtype=torch.float64)
    return float(1000 * (plant.position(th) - x).norm(dim=-1).mean())


def fmt(v, nd=3):
    return "–" if v is None else f"{v:.{nd}f}"


def rows_for(label, r, task, run_dir, plant):
    out = []
    for c, b in r["tasks"][task].items():
        mm_csv = csv_mm(run_dir / f"trajectory_{task}_{c}.csv", plant)
        out.append(f"| {label} | {c.upper()} | {b['cartesian_mm']['mean']:.3f} | {mm_csv:.3f} | {b['cartesian_mm']['max']:.2f} | "
                   f"{b['pixel']['mean']:.3f} | {b['max_joint_step_rad']:.3f} | {b['joint_steps_over_7deg']} | "
                   f"{fmt(b.get('closing_gap_rad'))} | {b['robot_moves_per_point']:.2f} |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sc", required=True, help="model=sc checkpoint (4 seeds, 50,000 samples)")
    ap.add_argument("--sc-paper", help="model=sc_paper checkpoint (the reproduction rows)")
    ap.add_argument("--out", default="outputs/tracking_report")
    ap.add_argument("--results", default="results")
    a = ap.parse_args()
    from vmc_torch.plant import Plant

    plant = Plant.default(dtype=torch.float64)
    out, res = Path(a.out), Path(a.results)
    res.mkdir(exist_ok=True)
    configs = [("sc, tracking (default)", a.sc, "track", []),
               ("sc, tracking, J by Broyden only", a.sc, "track_broyden", ["tracking.probe_every=0"]),
               ("sc, a reach per point, Eqs. (32)-(33)", a.sc, "reach_nbh", ["tracking.mode=reach", "neighbourhood=true"]),
               ("sc, a reach per point", a.sc, "reach", ["tracking.mode=reach", "neighbourhood=false"])]
    if a.sc_paper:
        configs.append(("sc_paper, a reach per point, Eqs. (32)-(33) (§4.5)", a.sc_paper, "sc_paper", []))
    head = ("| run | criterion | mm mean | mm (CSV) | mm max | px mean | max joint step (rad) | steps > 7° | "
            "closing gap (rad) | robot moves / point |\n|---|---|---|---|---|---|---|---|---|---|")
    md = [NOTES]
    for task, table in (("line", "Table IV: the straight line, Eq. (34), 600 points"),
                        ("ellipse", "Table V: the ellipse, Eq. (35), 628 points")):
        lines = [f"### {table}; one fine step per point, online learning on", "", head]
        for c, (mm, px) in PAPER[task].items():
            lines.append(f"| paper (Kumar et al. 2009) | {c.upper()} | {mm} | – | – | {px} | – | – | – | 2 |")
        for label, ck, name, extra in configs:
            d = out / f"{task}_{name}"
            r = evaluate(ck, d, f"task={task}", *extra)
            lines += rows_for(label, r, task, d, plant)
            if name == "track":
                secs = r["eval_seconds"]
                fig = d / "figures"
                n = "14" if task == "line" else "16"
                shutil.copy(fig / f"trajectory_{task}_3d.png", res / f"fig{n}a_{task}_3d.png")
                shutil.copy(fig / f"trajectory_{task}_joints.png", res / f"fig{n}b_{task}_joints.png")
                if task == "line":
                    fig15(d, res / "fig15_line_la_vs_ma.png")
        lines.append(f"\n(sc tracking, {r['n_seeds']} seeds x 3 criteria in one pass: {secs:.1f} s)\n")
        md += lines
    d = out / "ellipse_5laps"
    r = evaluate(a.sc, d, "task=ellipse", "task.laps=5")
    md += ["### The ellipse, five laps (3140 points), sc tracking", "",
           "| criterion | mm mean | mm (CSV) | max joint step (rad) | steps > 7° | closing gap (rad) | lap drift, lap 1 vs 5 (rad) | last two laps (rad) |",
           "|---|---|---|---|---|---|---|---|"]
    for c, b in r["tasks"]["ellipse"].items():
        md.append(f"| {c.upper()} | {b['cartesian_mm']['mean']:.4f} | {csv_mm(d / f'trajectory_ellipse_{c}.csv', plant):.4f} | "
                  f"{b['max_joint_step_rad']:.3f} | {b['joint_steps_over_7deg']} | {fmt(b.get('closing_gap_rad'))} | "
                  f"{fmt(b.get('lap_drift_rad'))} | {fmt(b.get('lap_drift_last_two_laps_rad'))} |")
    text = "\n".join(md) + "\n"
    (res / "tracking_tables.md").write_text(text)
    print(text)


def fig15(run_dir: Path, path: Path) -> None:
    """Fig. 15: the LA and MA joint trajectories of the line (first seed) on one plot."""
    from vmc_torch import figures  # Agg backend
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for c, style in (("la", "-"), ("ma", "--")):
        rows = [r for r in csv.DictReader((run_dir / f"trajectory_line_{c}.csv").open()) if r["seed"] == rows_seed(run_dir)]
        for j in range(6):
            ax.plot([float(r[f"theta{j + 1}"]) for r in rows], style, c=f"C{j}", lw=1.2,
                    label=f"{c.upper()} theta{j + 1}" if j < 6 else None)
    ax.set_xlabel("point"), ax.set_ylabel("joint angle (rad)")
    ax.set_title("line: lazy arm (solid) and minimum angle norm (dashed), first seed", fontsize=9)
    ax.legend(fontsize=6, ncol=4)
    figures.save(fig, path)


def rows_seed(run_dir: Path) -> str:
    with (run_dir / "trajectory_line_la.csv").open() as fh:
        return next(csv.DictReader(fh))["seed"]


if __name__ == "__main__":
    main()
