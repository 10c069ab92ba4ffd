#!/usr/bin/env bash
# Tables IV and V and the five-lap ellipse (results/tracking_tables.md) with Figs. 14-16 under
# results/, from a 4-seed sc checkpoint and (optionally) a 4-seed sc_paper checkpoint:
#   bash scripts/tracking_report.sh SC_CKPT [SC_PAPER_CKPT]     (about 30 minutes on a shared 2-core CPU: the reproduction rows take a reach per point)
# The checkpoints: python -m vmc_torch.train n_seeds=4 eval.n_test=2000 log.progress=false hydra.run.dir=DIR
# (model=sc_paper for the second).
set -euo pipefail
sc=${1:?usage: tracking_report.sh SC_CKPT [SC_PAPER_CKPT]}
python "$(dirname "$0")/tracking_report.py" --sc "$sc" ${2:+--sc-paper "$2"}
