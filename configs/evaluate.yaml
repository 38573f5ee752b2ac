# Plan every window of a split with a trained system and print the paper's metrics:
#   python recipes/evaluate.py                                   # newest best.pt of outputs/train/** and multirun/train/**
#   python recipes/evaluate.py checkpoint=outputs/train/ddn-T3/<run>   # a run directory or a .pt file
# The data options are those the checkpoint's training run used (data_from_run: true); data.* overrides
# apply only with data_from_run=false. docs/evaluation.md lists every key.
defaults:
  - data: default
  - logger: wandb
  - override hydra/help: recipe   # --help lists only this recipe's groups
  - _self_

checkpoint: null        # .pt file or training run directory; null = the newest best.pt under outputs/train or
                        # multirun/train (printed, with its training config and data digests: pass a path to be sure)
data_from_run: true     # take data.* and horizon from the training run's saved config
horizon: 3              # used only when data_from_run is false or the run has no saved config
split: test             # test | val
batch_size: 1024        # windows planned at once
device: auto            # auto | cpu | cuda | cuda:<i>
seed: 0                 # walkthrough shuffles and bootstrap resampling
confidence: 0.9         # bootstrap interval level
bootstrap_resamples: 1000
interval: videos        # bootstrap units: videos (all windows of a resampled video together) | windows (i.i.d.; too narrow)
miou_batch_size: 32     # mIoU (batch): windows per batch, in a seeded random order (PDPP: 32 per GPU); null = whole split
plan_samples: null      # DDN systems: K plans sampled from P for the probabilistic metrics (null: the checkpoint's model.plan_samples; 0: the planner's top K)
plan_weights: auto      # weights of the K plans of systems that return them: auto (the system's own where given, else softmax of scores) | softmax | uniform
walkthrough: true       # also order the shuffled clips of each window (systems that support it)
examples: 25            # example plans in words in the logger's table (<split>/example_plans); the first 5 are printed
progress: true          # tqdm bars while planning and ordering
planner:                # override the checkpoint's model.planner for this evaluation (null: keep it)
  type: null            #   beam | queue (the paper's priority-queue form)
  beam_width: null      #   eta
  expand_k: null        #   actions each node expands
  prior_weight: null    #   lambda in -||x - x_g||^2 + lambda * sum log P
  expansion: null       #   topk | sample
  mode: null            #   ddn | no_t | no_p

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:
    dir: outputs/evaluate/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # refuses a directory holding another run's results (it would overwrite them)
      _target_: ddn_rl.training.rundir.RunDirCallback
      resume_key: null
  job:
    chdir: true
