# Planning with an unknown horizon (recipes/variable_horizon.py, docs/variable_horizon.md):
#   python recipes/variable_horizon.py                          # train DDN and w/o T on T = 3, index retrieval per length, plan T = 3..6
#   python recipes/variable_horizon.py variable_horizon=quick   # a data subset, few epochs
#   python recipes/variable_horizon.py 'checkpoints={ddn: outputs/train/ddn-T3/<run>/checkpoints/best.pt}'
# Presets (configs/variable_horizon/): full (default), quick, smoke (seconds; tests).
defaults:
  - data: default
  - optim: default
  - _self_
  - variable_horizon: full
  - override hydra/help: recipe   # --help lists only this recipe's groups (overrides come last)

t_min: 3                 # the shortest length: test windows of every length t_min … t_max, and the lengths planned
t_max: 6
train_horizon: 3         # the windows a trainable system is trained on when no checkpoint is given (one model plans every length)
train_horizons: null     # e.g. [3, 4, 5, 6]: train on the windows of all these lengths instead (one length per batch, in proportion)
seed: 0
systems: [ddn, ddn_no_t, retrieval]
# {system: [rule, ...]}: the length rules scored (docs/variable_horizon.md); the known-length row is always added;
# the rules of systems not in `systems` are not used (add one with +rules.<system>=[...])
rules:
  ddn: [likelihood, likelihood+prior, epsilon, epsilon_relative, learned_stop, length_head]
  ddn_no_t: [log_prob, log_prob+prior, learned_stop, length_head]
  retrieval: [nearest, length_head]
# the heads of learned_stop (one per system, on its DDN's P) and length_head (one for every system), fitted on the
# training windows of every length t_min … t_max, the best epoch on their validation windows (ddn_rl/training/length_heads.py)
stop_head: {epochs: 10, lr: 1.0e-3, batch_size: 256, hidden: 64}
length_head: {epochs: 15, lr: 1.0e-3, batch_size: 256, hidden: 128}
# {system: {key: value}} merged into ddn_rl/conf/model/<system>.yaml; retrieval plans its own lengths only, so it needs no clips
model_overrides:
  retrieval: {walkthrough_index: false}
checkpoints: null        # {system: path}: load these instead of training (retrieval is always indexed per length)
# the comparison's optimisation (configs/compare.yaml), for every trainable system
optim:
  lr: 1.0e-3
  epochs: 20
  val_every: 2
  val_batch_size: 1024
batch_size: 256          # training windows per step
eval_batch_size: 1024    # windows per plan call
confidence: 0.9
n_resamples: 1000
eval_seed: 0
device: cpu
num_threads: 1           # torch intra-op threads (null: torch's default); 1 as in the comparison
progress: false

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:
    dir: outputs/variable_horizon/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # refuses a directory holding another run's results (it would overwrite them)
      _target_: ddn_rl.training.rundir.RunDirCallback
      resume_key: null
  job:
    chdir: true
