# Closed-loop, receding-horizon planning on held-out videos (recipes/closed_loop.py, docs/closed_loop.md):
#   python recipes/closed_loop.py                     # train each system, then plan the test split open and closed loop
#   python recipes/closed_loop.py closed_loop=quick   # a data subset, few epochs
# Presets (configs/closed_loop/): full (default), quick, smoke (seconds; tests).
defaults:
  - data: default
  - optim: default
  - _self_
  - closed_loop: full
  - override hydra/help: recipe   # --help lists only this recipe's groups (overrides come last)

horizons: [3]
seeds: [0, 1, 2]
systems: [random, retrieval, ddn_no_t, ddn, diffusion]   # every system that can replan
# {system: {key: value}} merged into ddn_rl/conf/model/<system>.yaml. The diffusion planner is also trained on
# suffixes of the windows here, so it has seen the shorter plans it is asked for after each step.
model_overrides:
  diffusion: {suffix_prob: 0.5}
recurrent_state: carry   # P's state (DDN, w/o T) along the true steps (carry, as P was trained) | reset before every replan
checkpoints: null        # {system: {T: path}}: load these instead of training (one seed only)
reuse_runs: []           # earlier compare / closed_loop run dirs (keep_checkpoints=true): a (T, seed, system) whose best.pt
                         # is there, trained with the same model config, is loaded, not retrained
# the comparison's optimisation (configs/compare.yaml), for every trainable system
optim:
  lr: 1.0e-3
  epochs: 20
  val_every: 2
  val_batch_size: 1024
batch_size: 256          # training windows per step
eval_batch_size: 1024    # test windows per plan call / per replayed env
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
    dir: outputs/closed_loop/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # refuses a directory holding another run's results (it would overwrite them)
      _target_: ddn_rl.training.rundir.RunDirCallback
      resume_key: null
  job:
    chdir: true
