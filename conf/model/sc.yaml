# vmc_torch's own redundancy-preserving SOM (the default): §4.2's architecture with the changes
# documented in vmc_torch/learners/sc.py, each behind its own flag (results/ablations.md). Its options,
# their defaults and what each means are declared once there (SCOptions); override any as
# model.<field>, and the test-time ones on a trained checkpoint as evaluate's reach.<field>.
defaults:
  - sc_schema
  - _self_
