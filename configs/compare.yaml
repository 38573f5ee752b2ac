# Compare every system of the paper on the same data and seeds (recipes/compare.py):
# Table 1 (procedure planning: SR, mAcc, mIoU) and Table 2 (walkthrough: Hamming, pairwise accuracy).
# Presets (configs/compare/): full (default; on a 2-core CPU about 31 min without the diffusion planner,
# 'planning_systems=[...]' without diffusion, and hours with it), quick (under 2 min measured on a 2-core
# CPU: 111 s by the recipe's clock, 117 s for the whole command, medians of 5), smoke (seconds; tests).
# Figures: docs/planning.md, "Speed".
defaults:
  - data: default        # curation options (configs/data/default.yaml) + data.cache_root
  - optim: default       # Adam, ReduceLROnPlateau, model selection (configs/optim/default.yaml)
  - logger: wandb        # offline W&B by default (configs/logger/); logger=none to skip
  - _self_
  - compare: full        # full | quick | smoke (configs/compare/)
  - override hydra/help: recipe   # --help lists only this recipe's groups (overrides come last)

horizons: [3, 4]
seeds: [0, 1, 2]
# Table 1 rows, in the paper's order
planning_systems: [random, retrieval, wltdo, uaaa, upn, diffusion, ddn_no_p, ddn_no_t, ddn_paper, ddn]
# Table 2 rows (systems in both lists are trained once per horizon and seed)
walkthrough_systems: [random, retrieval, visual_ordering, causal_infogan, ddn_no_t, ddn_no_p, ddn_paper, ddn]

# {system: {key: value}} merged into ddn_rl/conf/model/<system>.yaml
model_overrides: null  # e.g. model_overrides={ddn: {plan_samples: 100}}; on top of a preset's: +model_overrides.ddn.plan_samples=100

# the same optimisation for every trainable system (configs/optim/default.yaml, changed here) ...
# (lr 1e-3, not the paper's 1e-4: with a 20-epoch budget every system measured was far from converged at
# 1e-4, e.g. DDN w/o T 5 % vs 23 % val SR after 10 epochs; see docs/results.md)
optim:
  lr: 1.0e-3
  epochs: 20
  val_every: 2            # validate (model selection) every 2 epochs and after the last
  val_batch_size: 1024
  save_last: best_and_final  # no resume here: last.pt only when it becomes best.pt or ends the run
# ... and per-system changes: {system: {key: value}}
optim_overrides: null  # e.g. optim_overrides={diffusion: {val_every: 20}}

batch_size: 256          # training windows per step
eval_batch_size: 1024    # test windows per plan/order call
confidence: 0.9          # intervals: over seeds (tables) and bootstrap over windows (results.json)
n_resamples: 1000
eval_seed: 0             # the walkthrough shuffles and bootstrap resamples: identical for every system
device: cpu
num_threads: 1           # torch intra-op threads; null = torch's default (2 here). On the shared 2-core machine
                         # two spinning OpenMP threads ran ~9x slower than one while other jobs were busy; with
                         # OMP_WAIT_POLICY=PASSIVE (set by the recipe) two threads were ~1.5x faster than one
                         # on a quiet machine. 1 is what docs/results.md was measured with.
workers: 2               # (T, seed, system) jobs run at once, each in its own process at num_threads (2 suits
                         # this 2-core machine); 1 = one after another in this process; null = one per CPU.
                         # The tables are the same for any value: each job is seeded on its own and the
                         # results are gathered in the sequential order
progress: false          # a tqdm bar per training run
keep_checkpoints: false  # the tables are the product; retrieval checkpoints hold the whole index
reuse_runs: []           # earlier compare run dirs (kept checkpoints): a (T, seed, system) found there is evaluated, not retrained

logger:
  group: compare         # offline W&B: `wandb sync <run_dir>/wandb/offline-run-*` uploads it later

# {system: {data option: value}}: storage options for one system's copy of the same windows (checked:
# same windows, actions and observations). UAAA's recogniser runs over the frames of the start
# observation; storing frames makes every batch ~10x more expensive, so only UAAA reads them, and its
# batches carry the start observation's frames alone (batch_frames: start, a sixth of them at T = 3).
data_overrides:
  uaaa: {keep_frames: true, batch_frames: start}

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:
    dir: outputs/compare/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # refuses a directory holding another run's results (it would overwrite them)
      _target_: ddn_rl.training.rundir.RunDirCallback
      resume_key: null
  job:
    chdir: false
