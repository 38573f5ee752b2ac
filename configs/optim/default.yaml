# Paper defaults: Adam lr 1e-4, ReduceLROnPlateau(factor 0.5, patience 5) on the validation loss.
# Hydra checks it against its structured config, optim/base (ddn_rl.training.optim.TrainingConfig).
defaults:
  - base
  - _self_

name: adam               # adam | adamw
lr: 1.0e-4
weight_decay: 0.0
betas: [0.9, 0.999]
grad_clip: null          # max global gradient norm, or null
scheduler:
  name: plateau          # plateau | none
  factor: 0.5
  patience: 5            # in validations
  min_lr: 0.0
early_stopping: null     # stop after this many validations without a better selection score
val_every: 1             # validate (plan every val window) every k epochs, and after the last
val_batch_size: 256
selection: [success_rate, mean_accuracy]   # best checkpoint: lexicographic; "-loss" = lowest loss
steps_per_epoch: null    # default: ceil(train windows / batch_size), one pass
find_unused_parameters: false  # DDP only: true for systems with parameters a step may not use
save_last: every_epoch   # checkpoints/last.pt after every epoch | best_and_final: only after a best epoch and the final one
epochs: ${oc.select:epochs,200}  # the recipe's top-level `epochs` (train.yaml, sweep_horizon.yaml); compare.yaml sets it here
