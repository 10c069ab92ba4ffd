#!/usr/bin/env bash
# Ablation of model=ksom (the standard SOM of §3): the defaults (conf/model/ksom.yaml,
# vmc_torch/learners/ksom.py), the defaults before the explored fine move, the training margin's
# sweep, then one change each from the defaults without the margin (no_margin), the own-error
# brackets of Eqs. (11)-(12) on the defaults (and with the self-motion pull), and the old
# config. 20 seeds (the standard SOM is chaotic: four seeds decide little, results/baselines.md),
# 50,000 training samples, 5,000 test targets, 5 fine steps, eager (compile=false: the compiled
# step rounds differently on each CPU, and the standard SOM turns a rounding into another network).
#   bash scripts/ablation_ksom.sh [OUT_DIR]      (about 80 minutes on a 2-core CPU)
set -euo pipefail
out=${1:-outputs/ablation_ksom}
train() { name=$1; shift; python -m vmc_torch.train model=ksom n_seeds=20 eval.n_test=5000 compile=false \
  log.progress=false log.figures=false log.tensorboard=false hydra.run.dir=$out/$name "$@"; }
train defaults
train before model.explore=0 model.train_margin=0
train no_margin model.train_margin=0
train margin003 model.train_margin=0.03
train margin006 model.train_margin=0.06
train margin015 model.train_margin=0.15
train margin03 model.train_margin=0.3
train margin045 model.train_margin=0.45
train explore002 model.train_margin=0 model.explore=0.02
train explore0035 model.train_margin=0 model.explore=0.035
train explore007 model.train_margin=0 model.explore=0.07
train explore01 model.train_margin=0 model.explore=0.1
train theta_limit model.train_margin=0 model.theta_limit=true
train eta_a model.train_margin=0 'model.eta_a=[0.9,0.3]'
train eta_t model.train_margin=0 'model.eta_t=[0.5,0.2]'
train sigma05 model.train_margin=0 'model.sigma=[3.0,0.5]'
train sigma2 model.train_margin=0 'model.sigma=[2.0,1.0]'
train sigma4 model.train_margin=0 'model.sigma=[4.0,1.0]'
train a_init0 model.train_margin=0 model.a_init_scale=0
train no_limiter model.train_margin=0 model.limiter=false
train own_error model.own_error=true model.theta_limit=true
train own_error_alone model.own_error=true
train self_motion_pull model.own_error=true model.theta_limit=true model.self_motion_pull=0.1
train pull_margin02 model.own_error=true model.theta_limit=true model.self_motion_pull=0.1 model.train_margin=0.2
train old model.limiter=false model.theta_init=uniform model.explore=0 model.train_margin=0 'model.sigma=[3.0,0.1]'
# the standard SOM gives one answer per criterion: LA's means, medians and seeds
python - "$out" <<'PY'
import json, sys
from pathlib import Path
print("| variant (20 seeds) | mean mm (fine 1) | median (fine 1) | mean (fine 5) | median (fine 5) "
      "| seeds 0-3 mean (fine 1) | seeds above 60 mm | limit violations |")
print("|---|---|---|---|---|---|---|---|")
for name in ("defaults", "before", "no_margin", "margin003", "margin006", "margin015", "margin03", "margin045",
             "explore002", "explore0035", "explore007", "explore01", "theta_limit", "eta_a", "eta_t", "sigma05", "sigma2",
             "sigma4", "a_init0", "no_limiter", "own_error", "own_error_alone", "self_motion_pull",
             "pull_margin02", "old"):
    la = json.loads((Path(sys.argv[1]) / name / "results.json").read_text())["tasks"]["isolated"]["la"]
    m, md, seeds = la["cartesian_mm_by_step"], la["cartesian_mm_median_by_step"], la["cartesian_mm"]["per_seed"]
    print(f"| {name} | {m[1]:.2f} | {md[1]:.2f} | {m[5]:.2f} | {md[5]:.2f} | {sum(seeds[:4]) / 4:.1f} "
          f"| {sum(v > 60 for v in seeds)} | {100 * la['limit_violations']:.1f} % |")
PY
