# §4.2 as written: sub-clustering SOM, Eqs. (20)-(26). Its options, their defaults and what each
# means are declared once, in vmc_torch/learners/sc_paper.py (SubclusterOptions); override any as
# model.<field>.
defaults:
  - sc_paper_schema
  - _self_
