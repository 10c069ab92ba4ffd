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
compile: auto  # torch.compile the training step: true | false | auto (where inductor's cache holds the job, or a run long enough to repay compiling; docs/performance.md)
seeds_per_batch: 0  # seeds trained in one pass; the partition (so every network) depends on this and n_seeds only (0 = 10; a GPU: all)
workers: 0  # CPU processes running batches at once; changes no number (0 = one per core)
steps_per_call: 0  # compiled: training steps per call of one graph (0 = 1)

hydra:
  run:
    dir: ${vmc_or:${resume},outputs/${model.name}/${now:%Y-%m-%d_%H-%M-%S}}  # resume=DIR: that run's directory
  sweep:
    dir: multirun/${model.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.override_dirname}  # e.g. model.explore=0.05,seed=3: one folder per job
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [hydra/launcher, log.progress, log.figures, log.tensorboard, log.every, resume,
                       checkpoint.every_steps, checkpoint.every_minutes]
