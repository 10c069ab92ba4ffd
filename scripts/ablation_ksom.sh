#!/usr/bin/env bash
# Ablation of model=ksom (the standard SOM of §3): each row turns one of the chosen defaults off
# (conf/model/ksom.yaml, vmc_torch/learners/ksom.py), plus the old config; the paper's protocol:
# 4 seeds, 50,000 training samples, 5,000 test targets, 5 fine steps.
#   bash scripts/ablation_ksom.sh [OUT_DIR]      (about 12 minutes on an idle 2-core CPU, 25 on a shared one)
set -euo pipefail
out=${1:-outputs/ablation_ksom}
train() { name=$1; shift; python -m vmc_torch.train model=ksom n_seeds=4 eval.n_test=5000 log.progress=false \
  log.figures=false log.tensorboard=false hydra.run.dir=$out/$name "$@"; }
train all
train no_limiter model.limiter=false
train theta_uniform model.theta_init=uniform
train no_theta_limit model.theta_limit=false
train sigma01 'model.sigma=[3.0,0.1]'
train sigma2_05 'model.sigma=[2.0,0.5]'
train no_decay model.a_decay=0
train old model.limiter=false model.theta_init=uniform model.theta_limit=false 'model.sigma=[3.0,0.1]' model.a_decay=0
python scripts/ablation_table.py "ksom, all choices=$out/all" "limiter off=$out/no_limiter" \
  "theta_init uniform=$out/theta_uniform" "theta_limit off=$out/no_theta_limit" \
  "final sigma 0.1 (Table III)=$out/sigma01" "sigma 2.0 -> 0.5=$out/sigma2_05" "a_decay 0=$out/no_decay" "old config=$out/old"
# the standard SOM gives one answer per criterion: medians and per-seed means of LA
python - "$out" <<'PY'
import json, sys
from pathlib import Path
print("\n| variant | mean mm (fine 1) | median mm (fine 1) | mean mm (fine 5) | median mm (fine 5) | per-seed means (fine 1) | limit violations |")
print("|---|---|---|---|---|---|---|")
for name in ("all", "no_limiter", "theta_uniform", "no_theta_limit", "sigma01", "sigma2_05", "no_decay", "old"):
    la = json.loads((Path(sys.argv[1]) / name / "results.json").read_text())["tasks"]["isolated"]["la"]
    m, md = la["cartesian_mm_by_step"], la["cartesian_mm_median_by_step"]
    seeds = ", ".join(f"{v:.0f}" for v in la["cartesian_mm"]["per_seed"])
    print(f"| {name} | {m[1]:.2f} | {md[1]:.2f} | {m[5]:.2f} | {md[5]:.2f} | {seeds} | {la['limit_violations']:.4f} |")
PY
