# python -m vmc_torch.plant: print the default arm, rig, mm per pixel and workspace fraction.
defaults:
  - plant_schema
  - robot: powercube
  - camera: default
  - plant: default
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

hydra:
  run:
    dir: .  # writes nothing
  output_subdir: null
  job:
    chdir: false
