# python -m vmc_torch.train: train S networks in one pass, checkpoint, evaluate (§5.2-5.3.1).
defaults:
  - train_schema
  - robot: powercube
  - camera: default
  - plant: default
  - model: sc
  - _self_

n_seeds: 1
seed: 0
device: cpu
dtype: float32
compile: auto  # torch.compile the training step: true | false | auto (runs of >= 20,000 steps; compile_seconds apart)
steps_per_call: 0  # compiled: training steps per call of one graph, below 8 seeds a process (0 = auto: 1; 4 for long runs, README speed)

hydra:
  run:
    dir: ${oc.select:resume,outputs/${model.name}/${now:%Y-%m-%d_%H-%M-%S}}  # resume=DIR: that run's directory
  sweep:
    dir: multirun/${model.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}  # e.g. model.explore=0.05,seed=3: one folder per job
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [hydra/launcher, log.progress, log.figures, log.tensorboard, log.every, resume,
                       checkpoint.every_steps, checkpoint.every_minutes]
