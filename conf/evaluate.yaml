# python -m vmc_torch.evaluate checkpoint=PATH task=isolated|line|ellipse|csv
defaults:
  - evaluate_schema
  - task: isolated
  - _self_

hydra:
  run:
    dir: outputs/evaluate/${task.name}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
