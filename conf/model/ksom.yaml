# The standard SOM of §3, Eqs. (5)-(16): the baseline. Its options, their defaults and what each
# means are declared once, in vmc_torch/learners/ksom.py (KSOMOptions); override any as model.<field>.
defaults:
  - ksom_schema
  - _self_
