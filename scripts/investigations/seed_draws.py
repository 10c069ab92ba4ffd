"""How much a k-seed protocol's figures depend on which k seeds are drawn: every k-seed subset of
a many-seed run, each scored as the run of those k seeds would be (the seeds are independent, so a
subset's reaches are the k-seed run's: seeds 0-3 of a 20-seed ksom run give the 4-seed run's
39.17 mm to the digit).

    PYTHONPATH=. python scripts/investigations/seed_draws.py outputs/<ksom run>/checkpoint.safetensors
    PYTHONPATH=. python scripts/investigations/seed_draws.py CHECKPOINT --draw 4 --n-test 5000 --criterion la

For each subset: the mean and median Cartesian error after --report fine steps (1), the mean
after --later fine steps (5) and the share of reaches outside the limits up to --report (the
results.json `limit_violations`); printed: the share of subsets that meet issue 11's must-shows
(mean <= 60 mm, median <= 30 mm, the later mean below the report mean, violations <= 1 %), and
the subsets' spread. Reaches as `evaluate task=isolated` does (targets seed 12345)."""
from __future__ import annotations

import argparse
import itertools

import torch

from vmc_torch import pipeline


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--draw", type=int, default=4, help="seeds per subset (the protocol's)")
    ap.add_argument("--n-test", type=int, default=5000)
    ap.add_argument("--criterion", default="la")
    ap.add_argument("--report", type=int, default=1, help="the fine step the figures are read at")
    ap.add_argument("--later", type=int, default=5, help="the fine step whose mean must be below the report's")
    ap.add_argument("--workers", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_flush_denormal(True)
    loaded = pipeline.load(args.checkpoint)
    S = loaded.learner.n_seeds
    if not 1 <= args.draw <= S or not 0 <= args.report <= args.later:
        raise SystemExit(f"--draw {args.draw} must be in [1, {S}] and --report {args.report} <= --later {args.later}")
    errors = pipeline.evaluate_isolated(loaded.learner, loaded.plant, args.n_test, [args.criterion], args.later,
                                        workers=args.workers)[args.criterion]
    mm = errors["cartesian_mm"].double()  # [k+1, S, T]
    outside = errors["outside"][: args.report + 1].any(0).double().mean(-1)  # [S]
    subsets = torch.tensor(list(itertools.combinations(range(S), args.draw)))  # [N, draw]
    mean = mm[args.report].mean(-1)[subsets].mean(-1)  # equal targets per seed: the mean of the seeds' means
    later = mm[args.later].mean(-1)[subsets].mean(-1)
    violations = outside[subsets].mean(-1)
    median = torch.cat([mm[args.report][s].flatten(1).median(-1).values for s in subsets.split(256)])
    meets = {"mean <= 60 mm": mean <= 60, "median <= 30 mm": median <= 30,
             f"mean after {args.later} < after {args.report}": later < mean, "violations <= 1 %": violations <= 0.01}
    meets["the first three together"] = meets["mean <= 60 mm"] & meets["median <= 30 mm"] & later.lt(mean)
    meets["all four"] = meets["the first three together"] & meets["violations <= 1 %"]
    print(f"{loaded.meta.get('model', loaded.learner.name)}, {S} seeds, {args.n_test} targets, {args.criterion}; "
          f"per-seed mean after {args.report} fine step(s), mm: " + " ".join(f"{v:.0f}" for v in mm[args.report].mean(-1).tolist()))
    print(f"\n| {len(subsets):,} subsets of {args.draw} seeds | share |\n|---|---|")
    for name, ok in meets.items():
        print(f"| {name} | {100 * ok.double().mean().item():.1f} % |")
    q = torch.tensor([0.1, 0.25, 0.5, 0.75, 0.9], dtype=torch.float64)
    print(f"\nsubset mean after {args.report} (mm), 10/25/50/75/90 %: " + " / ".join(f"{v:.1f}" for v in torch.quantile(mean, q).tolist()))
    print(f"subset median after {args.report} (mm), 10/25/50/75/90 %: " + " / ".join(f"{v:.1f}" for v in torch.quantile(median, q).tolist()))
    first = subsets[0].tolist()
    print(f"seeds {first}: mean {mean[0]:.2f}, median {median[0]:.2f}, mean after {args.later} {later[0]:.2f}, "
          f"violations {violations[0]:.3f}")


if __name__ == "__main__":
    main()
