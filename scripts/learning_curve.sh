#!/usr/bin/env bash
# Learning curve of Table III's measure (coarse move + ONE fine step, 5,000 test targets): mean /
# median / p99 Cartesian error against n_train for model=sc and model=sc_paper, 2 seeds each.
#   bash scripts/learning_curve.sh [OUT_DIR] [SIZES...]   (default sizes 5000 10000 20000 50000 200000)
# Writes results/learning_curve.md and results/learning_curve.png (scripts/learning_curve.py).
# sc at 200,000 samples takes several minutes on a 2-core CPU: it runs last.
set -euo pipefail
out=${1:-outputs/learning_curve}
shift || true
sizes=${*:-5000 10000 20000 50000 200000}
train() { model=$1; n=$2; shift 2
  [ -f "$out/${model}_$n/results.json" ] && return 0  # resumable: a finished run is kept
  python -m vmc_torch.train model=$model n_seeds=2 data.n_train=$n eval.n_test=5000 log.progress=false \
    log.figures=false log.tensorboard=false hydra.run.dir=$out/${model}_$n "$@"; }
for model in sc_paper sc; do
  for n in $sizes; do train $model $n; done
done
python scripts/learning_curve.py "$out" --md results/learning_curve.md --png results/learning_curve.png
