"""Tables IV and V (line and ellipse tracking, §5.3.2-5.3.3), the five-lap ellipse and the same
paths on the imperfect lab arm (deploy=imperfect, §5.4), as results/tracking_tables.md, with
Figs. 14-16 as PNGs under results/.

  python scripts/tracking_report.py --sc CKPT [--sc-paper CKPT] [--reach-rows] [--out DIR] [--results results]

Runs `python -m vmc_torch.evaluate` for each row (fine_steps=1, online=true, every criterion and
seed in one pass) and recomputes each mean Cartesian error from the trajectory CSV with the plant's
forward kinematics (the `mm (CSV)` column). Every row shows the worst seed's largest joint step
and closing gap. Rows: the paper; sc's tracking mode (the default); with --reach-rows also J by
Broyden alone and the paper's protocol (a reach per point; sc_paper with --sc-paper), which take
about 30 minutes more on a shared 2-core CPU.
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PAPER = {"line": {"la": (2.91, 0.75), "ma": (2.70, 0.63), "mc": (34.78, 9.74)},
         "ellipse": {"la": (1.44, 0.42), "ma": (1.28, 0.42), "mc": (22.78, 6.82)}}
SEVEN_DEG = 0.122  # rad, the bound on a joint step between points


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


def worst(b, key):
    """The worst seed's value of a per-seed list (and which seed): 'value (seed k)'."""
    per = b.get(key + "_per_seed")
    if not per:
        return "–"
    i = max(range(len(per)), key=per.__getitem__)
    return f"{per[i]:.3f} (#{i})"


def start_note(b) -> str:
    sb = b.get("start_branch")
    return "–" if not sb else f"{sb['seeds_off_criterion_choice']}"


def rows_for(label, r, task, run_dir, plant, csv_col=True):
    out = []
    for c, b in r["tasks"][task].items():
        mm_csv = f"{csv_mm(run_dir / f'trajectory_{task}_{c}.csv', plant):.3f} | " if csv_col else ""
        out.append(f"| {label} | {c.upper()} | {b['cartesian_mm']['mean']:.3f} | {mm_csv}{b['cartesian_mm']['max']:.2f} | "
                   f"{b['pixel']['mean']:.3f} | {fmt(b.get('pixel_true', {}).get('mean'))} | "
                   f"{worst(b, 'max_joint_step_rad')} | {b['joint_steps_over_7deg']} | {worst(b, 'closing_gap_rad')} | "
                   f"{b.get('coarse_moves', '–')} | {b.get('recovered_points', '–')} | {start_note(b)} | "
                   f"{b['robot_moves_per_point']:.2f} |")
    return out


HEAD = ("| run | criterion | mm mean | mm (CSV) | mm max | px mean (seen) | px mean (true) | worst seed's max joint step "
        "(rad) | steps > 7° | worst seed's closing gap (rad) | coarse moves | recovered points | seeds off the criterion's "
        "start | robot moves / point |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")


def notes(a, n_seeds, commit, load) -> str:
    return f"""# Tracking: Tables IV and V, five laps, and the imperfect lab arm

Command: `bash scripts/tracking_report.sh {a.sc}{' ' + a.sc_paper if a.sc_paper else ''}` (every row
`python -m vmc_torch.evaluate checkpoint=... task=line|ellipse fine_steps=1 online=true [deploy=imperfect]`,
all criteria and seeds in one pass). Machine: {platform.node()} ({os.cpu_count()} cores, shared), CPU,
{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC, commit {commit}, load average {load}.
Checkpoint: {n_seeds} seeds, 50,000 samples, `model=sc` (trained with `compile=false`).

Columns: `mm (CSV)` is recomputed from trajectory_<task>_<crit>.csv with the plant's forward kinematics;
`px (seen)` is what the cameras report (with the imperfect arm's 0.3 px noise and whole pixels),
`px (true)` where the arm really is in the (true) images, noise-free. Joint steps are between
consecutive points (the first point excluded); the worst seed's value is shown with its index (#k
in the checkpoint's seed order). `coarse moves`: fresh coarse moves after the first point (0 unless
`tracking.branch_change=true`); `recovered points`: points the arm missed by more than
`tracking.far_px` and was servoed back to in its branch; `seeds off the criterion's start`: seeds
whose start branch is not the criterion's own first choice (its predicted path would reach a
limit, near a singular configuration or leave the network's answers; results.json
`start_branch` says which and why per seed). Tracking moves per point: one move and one fine move
(2), plus joint probes every 4 points (6 moves, 1.5 a point; on the noisy arm 12 moves both ways,
3 a point).

What a user needs to know: `evaluate ... task=line|ellipse|csv` tracks in `sc`'s tracking mode.
The start branch is chosen among the criterion's candidates for a path the learnt model predicts
the arm can follow (`tracking.start=predict`; `criterion` is the old behaviour) and then kept: a
missed point is servoed back to in the same branch; `tracking.branch_change=true` allows a fresh
coarse move into another branch, counted as `coarse_moves`. On a noisy sensor (`deploy=imperfect`,
`plant=imperfect`, or `tracking.noise_px=...`) the tracker filters where the arm is seen, probes
with larger moves both ways and learns J only from long displacements; with an exact sensor it
behaves as before. Online learning stays on; on a noisy sensor a fine move teaches A in
proportion to its signal to noise (the sub-pixel fine moves of tracking teach it little).

Why the condition number and not only the room picks the start: on the development checkpoint
(seeds 11-14, not the one below) every start candidate of the ellipse was tracked in turn
(`start=criterion` with a criterion forcing candidate k, commit e86b037): 41 of 72 candidates
lose the path. Each seed's best-conditioned predicted path followed it; every path predicted to
leave the network's answers lost it; the predicted room alone did not separate them (clean
0.02-0.28, lost 0.00-0.10). With `start_cond_ratio=1.5` and `start_room_min=0.05` one of the 12
candidates left viable (1, 6, 2 and 3 per seed) lost the path (seed 12). Both values were set
there; the 20-seed checkpoint below (seeds 100-119) was not looked at before this run.
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sc", required=True, help="model=sc checkpoint (20 seeds, 50,000 samples)")
    ap.add_argument("--sc-paper", help="model=sc_paper checkpoint (the reproduction rows, with --reach-rows)")
    ap.add_argument("--reach-rows", action="store_true", help="also J by Broyden alone and a reach per point")
    ap.add_argument("--out", default="outputs/tracking_report")
    ap.add_argument("--results", default="results")
    a = ap.parse_args()
    from vmc_torch.plant import Plant

    plant = Plant.default(dtype=torch.float64)
    out, res = Path(a.out), Path(a.results)
    res.mkdir(parents=True, exist_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    load = " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").exists() else "?"
    configs = [("sc, tracking (default)", a.sc, "track", [])]
    if a.reach_rows:
        configs += [("sc, tracking, J by Broyden only", a.sc, "track_broyden", ["tracking.probe_every=0"]),
                    ("sc, a reach per point, Eqs. (32)-(33)", a.sc, "reach_nbh", ["tracking.mode=reach", "neighbourhood=true"]),
                    ("sc, a reach per point", a.sc, "reach", ["tracking.mode=reach", "neighbourhood=false"])]
        if a.sc_paper:
            configs.append(("sc_paper, a reach per point, Eqs. (32)-(33) (§4.5)", a.sc_paper, "sc_paper", []))
    md, seconds, n_seeds = [], {}, None
    for task, table in (("line", "Table IV: the straight line, Eq. (34), 600 points"),
                        ("ellipse", "Table V: the ellipse, Eq. (35), 628 points")):
        lines = [f"## {table}; exact model, one fine step per point, online learning on", "", HEAD]
        for c, (mm, px) in PAPER[task].items():
            lines.append(f"| paper (Kumar et al. 2009) | {c.upper()} | {mm} | – | – | {px} | – | – | – | – | – | – | – | 2 |")
        for label, ck, name, extra in configs:
            d = out / f"{task}_{name}"
            r = evaluate(ck, d, f"task={task}", *extra)
            n_seeds = r["n_seeds"]
            lines += rows_for(label, r, task, d, plant)
            if name == "track":
                seconds[task] = r["eval_seconds"]
                fig = d / "figures"
                n = "14" if task == "line" else "16"
                shutil.copy(fig / f"trajectory_{task}_3d.png", res / f"fig{n}a_{task}_3d.png")
                shutil.copy(fig / f"trajectory_{task}_joints.png", res / f"fig{n}b_{task}_joints.png")
                if task == "line":
                    fig15(d, res / "fig15_line_la_vs_ma.png")
        lines.append(f"\n(sc tracking, {n_seeds} seeds x 3 criteria x {600 if task == 'line' else 628} points in one "
                     f"pass: {seconds[task]:.1f} s, load average {load})\n")
        md += lines
    d = out / "ellipse_5laps"
    r = evaluate(a.sc, d, "task=ellipse", "task.laps=5")
    md += ["## The ellipse, five laps (3140 points), exact model, sc tracking", "",
           "| criterion | mm mean | mm (CSV) | worst seed's max joint step (rad) | steps > 7° | worst seed's closing gap (rad) | "
           "worst seed's lap drift, lap 1 vs 5 (rad) | last two laps (rad) | coarse moves | recovered points |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for c, b in r["tasks"]["ellipse"].items():
        md.append(f"| {c.upper()} | {b['cartesian_mm']['mean']:.4f} | {csv_mm(d / f'trajectory_ellipse_{c}.csv', plant):.4f} | "
                  f"{worst(b, 'max_joint_step_rad')} | {b['joint_steps_over_7deg']} | {worst(b, 'closing_gap_rad')} | "
                  f"{worst(b, 'lap_drift_rad')} | {fmt(b.get('lap_drift_last_two_laps_rad'))} | {b['coarse_moves']} | "
                  f"{b['recovered_points']} |")
    laps = r
    md += ["", "## The imperfect lab arm (deploy=imperfect: links ±3 mm, joint zeros ±1°, cameras ±5 mm / ±0.3°, "
           "0.3 px noise, whole pixels), sc tracking", "",
           "The network keeps the units it was trained in; targets are what the true cameras see of the path "
           "(noise-free), mm is where the true arm is against the path.", "", HEAD]
    imperfect = {}
    for task in ("line", "ellipse"):
        d = out / f"{task}_imperfect"
        imperfect[task] = r = evaluate(a.sc, d, f"task={task}", "deploy=imperfect")
        md += rows_for(f"{task}, deploy=imperfect", r, task, d, plant, csv_col=True)
    md += ["", "(mm (CSV) on the imperfect arm is the nominal model's forward kinematics of the commanded joints, "
           "not the true arm's: it differs by the model gap.)", ""]
    md += targets_table(a, {"line": None, "ellipse": None}, out, laps, imperfect, seconds)
    text = notes(a, n_seeds, commit, load) + "\n" + "\n".join(md) + "\n"
    tmp = res / ".tracking_tables.md.tmp"
    tmp.write_text(text)
    os.replace(tmp, res / "tracking_tables.md")
    print(text)


def targets_table(a, _, out: Path, laps, imperfect, seconds):
    """The issue's bounds, each against its measured worst value."""
    exact = {t: json.loads((out / f"{t}_track" / "results.json").read_text()) for t in ("line", "ellipse")}
    rows = ["## Against the bounds (issue 40)", "", "| bound | measured (worst over criteria and seeds) | met? |", "|---|---|---|"]

    def add(what, value, bound):
        rows.append(f"| {what} <= {bound} | {value:.4f} | {'yes' if value <= bound else 'no'} |")

    crit = ("la", "ma", "mc")
    for t in ("line", "ellipse"):
        b = exact[t]["tasks"][t]
        add(f"exact {t}, mean mm", max(b[c]["cartesian_mm"]["mean"] for c in crit), 0.1)
        add(f"exact {t}, every seed's largest joint step (rad)", max(b[c]["max_joint_step_rad"] for c in crit), SEVEN_DEG)
    b = exact["ellipse"]["tasks"]["ellipse"]
    add("exact ellipse, closing gap (rad)", max(b[c]["closing_gap_rad"] for c in crit), 0.05)
    b = laps["tasks"]["ellipse"]
    add("exact five laps, mean mm", max(b[c]["cartesian_mm"]["mean"] for c in crit), 0.1)
    add("exact five laps, largest joint step (rad)", max(b[c]["max_joint_step_rad"] for c in crit), SEVEN_DEG)
    add("exact five laps, lap drift (rad)", max(b[c]["lap_drift_rad"] for c in crit), 0.05)
    for t in ("line", "ellipse"):
        b = imperfect[t]["tasks"][t]
        add(f"imperfect {t} LA / MA, mean mm", max(b[c]["cartesian_mm"]["mean"] for c in ("la", "ma")), 4.0)
        add(f"imperfect {t} LA / MA, mean px seen", max(b[c]["pixel"]["mean"] for c in ("la", "ma")), 1.2)
        add(f"imperfect {t} LA / MA, mean px true", max(b[c]["pixel_true"]["mean"] for c in ("la", "ma")), 1.2)
        add(f"imperfect {t} LA / MA, largest joint step (rad)", max(b[c]["max_joint_step_rad"] for c in ("la", "ma")), SEVEN_DEG)
    b = imperfect["ellipse"]["tasks"]["ellipse"]
    add("imperfect ellipse LA / MA, closing gap (rad)", max(b[c]["closing_gap_rad"] for c in ("la", "ma")), 0.1)
    add("ellipse, 20 seeds x 3 criteria x 628 points (s)", seconds["ellipse"], 30.0)
    return rows + [""]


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
