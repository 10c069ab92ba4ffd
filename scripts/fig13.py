"""Fig. 13 (mean and median Cartesian error versus fine steps) and Fig. 12 (per-seed error of the
standard SOM and sc) from training runs' results.json; writes PNGs and prints Markdown tables.

    python scripts/fig13.py RUN_DIR [RUN_DIR ...] [--criterion la] [--out results/] [--ksom-pool RUN_DIR]

--ksom-pool: the paper's protocol for the standard SOM in Fig. 13 (§5.3.1: "we have taken the
initial network parameter corresponding to run 14, where both ... have the same level of
performance"): from a many-seed ksom run, the seed with the lowest mean error after one fine step
is reached again on 1,000 targets (the paper's count) with 20 fine steps and drawn as its own curve.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(run_dir: Path, criterion: str):
    r = json.loads((run_dir / "results.json").read_text())
    iso = r["tasks"]["isolated"]
    return r["model"], r, iso.get(criterion) or next(iter(iso.values()))


def best_seed(run_dir: Path, criterion: str, n_test: int, fine_steps: int = 20):
    """(label, results, report) for the seed of run_dir's checkpoint with the lowest mean error after
    one fine step, reached on n_test targets with fine_steps fine steps (vmc_torch.pipeline)."""
    import torch

    from vmc_torch.pipeline import evaluate_isolated, load as load_checkpoint

    loaded = load_checkpoint(run_dir / "checkpoint.safetensors")
    mm = evaluate_isolated(loaded.learner, loaded.plant, n_test, [criterion], fine_steps)[criterion]["cartesian_mm"]
    per_seed = mm[1].mean(-1)  # [S]
    best = int(per_seed.argmin())
    seed = loaded.meta["seeds"][best] if "seeds" in loaded.meta else best
    print(f"{run_dir}: mean mm after one fine step per seed: " + ", ".join(f"{v:.1f}" for v in per_seed.tolist())
          + f"; best: seed {seed}\n")
    by_step = mm[:, best]  # [k+1, T]
    rep = {"cartesian_mm_by_step": by_step.mean(-1).tolist(),
           "cartesian_mm_median_by_step": by_step.median(-1).values.tolist(),
           "cartesian_mm": {"per_seed": [float(per_seed[best])]}}
    label = f"ksom, best of {per_seed.numel()} seeds (seed {seed}, {n_test} targets)"
    return "ksom, best seed", {"n_seeds": 1, "label": label}, rep


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--criterion", default="la")
    p.add_argument("--out", type=Path, default=Path("results"))
    p.add_argument("--ksom-pool", type=Path, default=None,
                   help="a ksom run of many seeds: add the curve of its best seed (the paper's run-14 protocol)")
    p.add_argument("--pool-targets", type=int, default=1000)
    args = p.parse_args(argv)
    runs = [load(d, args.criterion) for d in args.runs]
    if args.ksom_pool is not None:
        runs.append(best_seed(args.ksom_pool, args.criterion, args.pool_targets))
    args.out.mkdir(parents=True, exist_ok=True)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for model, r, rep in runs:
        for ax, key in zip(axes, ("cartesian_mm_by_step", "cartesian_mm_median_by_step")):
            ys = [max(v, 1e-4) for v in rep[key]]
            ax.semilogy(range(len(ys)), ys, marker="o", ms=3, label=r.get("label") or f"{model} ({r['n_seeds']} seeds)")
    for ax, what in zip(axes, ("mean", "median")):
        ax.axhline(0.1, color="0.6", lw=0.8, ls="--")
        ax.set_xlabel("fine steps (0 = coarse)")
        ax.set_title(f"{what} Cartesian error, criterion {args.criterion} (Fig. 13)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("mm (log)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out / "fig13_error_vs_fine_steps.png", dpi=110)

    per_seed = {m: rep["cartesian_mm"]["per_seed"] for m, _, rep in runs if m in ("ksom", "sc")}
    if per_seed:
        fig, ax = plt.subplots(figsize=(6, 4))
        for m, v in per_seed.items():
            ax.plot(range(len(v)), v, marker="s", label=m)
        ax.set_xlabel("seed (network)")
        ax.set_ylabel("mean error after one fine step (mm)")
        ax.set_yscale("log")
        ax.set_title("per-seed error (Fig. 12)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(args.out / "fig12_per_seed.png", dpi=110)

    steps = max(len(rep["cartesian_mm_by_step"]) for _, _, rep in runs)
    shown = [k for k in (0, 1, 2, 3, 5, 10, 15, 17, 20) if k < steps]
    print(f"mean (median) Cartesian error in mm by fine step, criterion {args.criterion}:\n")
    print("| model | " + " | ".join(str(k) for k in shown) + " | first step with mean <= 0.1 mm |")
    print("|---|" + "---|" * (len(shown) + 1))
    for model, _, rep in runs:
        m, md = rep["cartesian_mm_by_step"], rep["cartesian_mm_median_by_step"]
        first = next((k for k, v in enumerate(m) if v <= 0.1), None)
        print(f"| {model} | " + " | ".join(f"{m[k]:.2f} ({md[k]:.2f})" for k in shown)
              + f" | {first if first is not None else 'not within ' + str(len(m) - 1)} |")
    if per_seed:
        print("\nper-seed mean error after one fine step (mm), Fig. 12:\n")
        for m, v in per_seed.items():
            print(f"- {m}: " + ", ".join(f"{x:.2f}" for x in v))
    print(f"\nwrote {args.out / 'fig13_error_vs_fine_steps.png'}" + (f", {args.out / 'fig12_per_seed.png'}" if per_seed else ""))


if __name__ == "__main__":
    main()
