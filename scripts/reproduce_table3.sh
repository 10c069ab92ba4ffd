#!/usr/bin/env bash
# Table III on the paper's protocol: 7x7x7, 50,000 training samples, 20,000 test targets,
# coarse + one fine movement (and up to 5), 20 seeds batched in one process per learner.
# Also the 1-seed runs that time what batching the seeds costs.
#   bash scripts/reproduce_table3.sh [OUT_DIR [OVERRIDE ...]]   (e.g. compile=true; every train gets them)
set -euo pipefail
out=${1:-outputs/table3}
shift $(( $# > 0 ? 1 : 0 ))
for model in sc sc_paper ksom; do
  python -m vmc_torch.train model=$model n_seeds=20 log.progress=false "$@" hydra.run.dir=$out/${model}_s20
  python -m vmc_torch.train model=$model n_seeds=1 eval.n_test=2000 log.progress=false log.figures=false \
    "$@" hydra.run.dir=$out/${model}_s1
done
# the model-based reference learns nothing, so one "seed" is all of it
python -m vmc_torch.train model=ibvs log.progress=false "$@" hydra.run.dir=$out/ibvs
python -m vmc_torch.aggregate --table table3 $out/sc_s20 $out/sc_paper_s20 $out/ksom_s20 $out/ibvs
for model in sc sc_paper ksom; do
  python - "$out" "$model" <<'PY'
import json, sys
out, m = sys.argv[1:]
t1 = json.load(open(f"{out}/{m}_s1/results.json"))["train_seconds"]
t20 = json.load(open(f"{out}/{m}_s20/results.json"))["train_seconds"]
print(f"{m}: train_seconds n_seeds=1 {t1:.1f} s, n_seeds=20 {t20:.1f} s, ratio {t20 / t1:.2f}")
PY
done
