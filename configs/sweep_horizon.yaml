# Success rate, mean accuracy and mIoU against the planning horizon T (the paper's bar plot):
#   python recipes/sweep_horizon.py                         # train DDN and retrieval for T = 3..6, plot
#   python recipes/sweep_horizon.py 'checkpoints={ddn: {3: outputs/train/ddn-T3/<run>/checkpoints/best.pt}}'
defaults:
  - data: default
  - optim: default
  - logger: wandb
  - override hydra/help: recipe   # --help lists only this recipe's groups
  - _self_

horizons: [3, 4, 5, 6]
systems: [ddn, retrieval]
# null, not {}: a command-line mapping (`'checkpoints={ddn: {3: path}}'`) then replaces it; an empty {} is a
# closed struct node hydra refuses to add keys to ("Key 'ddn' is not in struct")
model_overrides: null   # {system: {key: value}} merged into ddn_rl/conf/model/<system>.yaml
checkpoints: null       # {system: {T: path}}: load these instead of training
epochs: 25              # per trainable system and horizon
batch_size: 256
eval_batch_size: 1024
seed: 0
device: auto
confidence: 0.9
n_resamples: 1000
progress: true

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:
    dir: outputs/sweep_horizon/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # refuses a directory holding another run's results (it would overwrite them)
      _target_: ddn_rl.training.rundir.RunDirCallback
      resume_key: null
  job:
    chdir: true
