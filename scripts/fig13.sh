#!/usr/bin/env bash
# Fig. 13 (error versus fine steps, 0-20) for sc, sc_paper, ksom and ibvs, and Fig. 12 (per-seed
# error of ksom vs sc): 4 seeds, 50,000 training samples, 5,000 test targets, criterion la; and the
# paper's protocol for the standard SOM (its run 14): the best of 20 ksom seeds, 1,000 targets.
#   bash scripts/fig13.sh [OUT_DIR [OVERRIDE ...]]   (e.g. compile=true; every train gets them)
set -euo pipefail
out=${1:-outputs/fig13}
shift $(( $# > 0 ? 1 : 0 ))
for model in sc sc_paper ksom ibvs; do
  python -m vmc_torch.train model=$model n_seeds=4 eval.n_test=5000 eval.fine_steps=20 eval.criteria=[la,ma] \
    log.progress=false log.figures=false "$@" hydra.run.dir=$out/$model
done
python -m vmc_torch.train model=ksom n_seeds=20 eval.n_test=5000 log.progress=false log.figures=false \
  "$@" hydra.run.dir=$out/ksom20
python scripts/fig13.py $out/sc $out/sc_paper $out/ksom $out/ibvs --ksom-pool $out/ksom20 --out results/
