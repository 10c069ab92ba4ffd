# The standard SOM of §3, Eqs. (5)-(16): the baseline. Its options, their defaults and what each
# means are declared once, in vmc_torch/learners/ksom.py (KSOMOptions: the hard limiter, theta at
# the range centre, final sigma 1.0 instead of Table III's 0.1, an explored training fine move; ablation:
# scripts/ablation_ksom.sh); override any as model.<field>.
defaults:
  - ksom_schema
  - _self_
