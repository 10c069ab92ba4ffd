# The model-based reference controller (no learning): damped-least-squares IK on the plant's model
# to the target triangulated from the two images, then image-based visual servoing with the
# model's image Jacobian (Eq. 28 with a model A). Options: vmc_torch/learners/ibvs.py (IBVSOptions).
defaults:
  - ibvs_schema
  - _self_
