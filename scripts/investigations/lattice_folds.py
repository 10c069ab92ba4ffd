"""Per seed, how far apart lattice neighbours sit in w (the input map) and in theta (the output map)
of a ksom checkpoint: a seed whose theta map is folded across redundant branches shows a few
neighbour pairs that jump by more than --fold (normalised joint units) while its w map is as
ordered as any other seed's (README, Baselines: the trapped seeds).

    python scripts/investigations/lattice_folds.py outputs/ksom/<run>/checkpoint.safetensors [--fold 1.0]

If the run's results.json sits beside the checkpoint, its per-seed mean error after the report
step (isolated targets, criterion la) is printed beside each seed.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from vmc_torch.pipeline import load


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--fold", type=float, default=1.0, help="a theta jump above this is a fold (normalised)")
    args = parser.parse_args()
    if not args.fold > 0:
        raise SystemExit(f"error: --fold must be > 0 (normalised joint units), got {args.fold}")
    loaded = load(args.checkpoint)
    learner = loaded.learner
    if loaded.meta["model"] != "ksom":
        raise SystemExit(f"error: {args.checkpoint} holds model={loaded.meta['model']}; expected ksom "
                         "(one theta per neuron)")
    w_jumps = learner.lattice.neighbour_jumps(learner.state["w"])  # [S, P]
    theta = learner.state["theta"]  # [S, L, n]
    theta_jumps = learner.lattice.neighbour_jumps(theta)
    outside = (theta.abs() > 1).any(-1).double().mean(-1)  # [S]: neurons with a joint past a limit
    results = Path(args.checkpoint).with_name("results.json")
    per_seed = None
    if results.exists():
        la = json.loads(results.read_text())["tasks"].get("isolated", {}).get("la")
        per_seed = la["cartesian_mm"]["per_seed"] if la else None
    print(f"{loaded.meta['n_seeds']} seeds, {w_jumps.shape[1]} neighbour pairs, fold: theta jump > {args.fold}")
    print("| seed | w jump median / max | theta jump median / max | theta folds | neurons past a limit |"
          + (" mean mm (la) |" if per_seed else ""))
    print("|---|---|---|---|---|" + ("---|" if per_seed else ""))
    for s, seed in enumerate(loaded.meta["seeds"]):
        row = (f"| {seed} | {w_jumps[s].median():.2f} / {w_jumps[s].max():.2f} "
               f"| {theta_jumps[s].median():.2f} / {theta_jumps[s].max():.2f} "
               f"| {int((theta_jumps[s] > args.fold).sum())} | {100 * outside[s]:.0f} % |")
        print(row + (f" {per_seed[s]:.1f} |" if per_seed else ""))


if __name__ == "__main__":
    main()
