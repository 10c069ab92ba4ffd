#!/usr/bin/env bash
# Tables IV and V, the five-lap ellipse and both paths on the imperfect lab arm
# (results/tracking_tables.md) with Figs. 14-16 under results/, from a 20-seed sc checkpoint:
#   bash scripts/tracking_report.sh SC_CKPT [SC_PAPER_CKPT] [--reach-rows]
# (about 10 minutes on a shared 2-core CPU; --reach-rows adds the reach-per-point rows, 30 more).
# The checkpoint: python -m vmc_torch.train n_seeds=20 seed=100 compile=false eval.n_test=500 \
#   log.progress=false hydra.run.dir=DIR  (model=sc_paper n_seeds=4 for the second)
set -euo pipefail
sc=${1:?usage: tracking_report.sh SC_CKPT [SC_PAPER_CKPT] [--reach-rows]}
shift
paper=()
if [[ $# -gt 0 && $1 != --* ]]; then paper=(--sc-paper "$1"); shift; fi
python "$(dirname "$0")/tracking_report.py" --sc "$sc" "${paper[@]}" "$@"
