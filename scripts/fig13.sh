#!/usr/bin/env bash
# Fig. 13 (error versus fine steps, 0-20) for sc, sc_paper, ksom and ibvs, and Fig. 12 (per-seed
# error of ksom vs sc): 4 seeds, 50,000 training samples, 5,000 test targets, criterion la.
#   bash scripts/fig13.sh [OUT_DIR]      (about 10 minutes on a 2-core CPU)
set -euo pipefail
out=${1:-outputs/fig13}
for model in sc sc_paper ksom ibvs; do
  python -m vmc_torch.train model=$model n_seeds=4 eval.n_test=5000 eval.fine_steps=20 eval.criteria=[la,ma] \
    log.progress=false log.figures=false hydra.run.dir=$out/$model
done
python scripts/fig13.py $out/sc $out/sc_paper $out/ksom $out/ibvs --out results/
