#!/usr/bin/env bash
# Ablation of model=sc (results/ablations.md): each row turns one change off from the defaults; 2 seeds, 50,000
# training samples, 5,000 test targets. Training-time changes are trained; test-time options
# (reach.<option>) are evaluated on the default run's checkpoint.
#   bash scripts/ablation_sc.sh [OUT_DIR]      (about 25 minutes on a 2-core CPU)
set -euo pipefail
out=${1:-outputs/ablation}
train() { name=$1; shift; python -m vmc_torch.train n_seeds=2 eval.n_test=5000 log.progress=false log.figures=false \
  hydra.run.dir=$out/$name "$@"; }
evaluate() { name=$1; shift; python -m vmc_torch.evaluate checkpoint=$out/all/checkpoint.safetensors n_test=5000 \
  hydra.run.dir=$out/$name "$@"; }
train all model=sc
train no_anchor model=sc model.anchor=false model.quadratic=false
train eq26 model=sc model.jacobian=eq26 model.quadratic=false
train linear model=sc model.quadratic=false
train no_explore model=sc model.explore=0
train sigma15 model=sc 'model.sigma=[3.0,1.5]'
train sc_paper model=sc_paper
evaluate min_moves0 reach.min_moves=0
evaluate radius0 reach.anchor_radius=0
evaluate cond_off reach.max_cond_ratio=0
evaluate no_broyden reach.broyden=false
evaluate backtracks0 reach.backtracks=0
evaluate no_limit_aware reach.limit_aware=false
evaluate probe0 reach.probe=0
evaluate error_ratio0 reach.max_error_ratio=0
evaluate fine_anchor reach.fine_point=anchor
python -m vmc_torch.aggregate --table ablation "sc, all changes=$out/all" "quadratic off (linear RLS)=$out/linear" \
  "anchor off (linear)=$out/no_anchor" "jacobian eq26 (linear)=$out/eq26" "explore 0=$out/no_explore" \
  "final sigma 1.5 (Table III)=$out/sigma15" "min_moves 0=$out/min_moves0" \
  "anchor_radius 0=$out/radius0" "max_cond_ratio 0=$out/cond_off" "broyden off=$out/no_broyden" \
  "backtracks 0=$out/backtracks0" "limit_aware off=$out/no_limit_aware" "probe 0=$out/probe0" \
  "max_error_ratio 0=$out/error_ratio0" "fine_point anchor=$out/fine_anchor" "sc_paper (no change)=$out/sc_paper"
