# Train a TorchRL DQN policy inside DDN's latent env, from dataset queries, and plan the test split with it:
#   python recipes/policy_in_latent_env.py checkpoint=outputs/train/ddn-T3/<run>/checkpoints/best.pt
#   python recipes/policy_in_latent_env.py                 # trains a small DDN first (ddn.*, data.max_videos)
# (docs/planning.md, "A TorchRL policy in the latent env")
defaults:
  - data: default       # the queries' data (a checkpoint's own data options are not read: set them to match)
  - model: ddn          # the DDN trained first when checkpoint=null
  - override hydra/help: recipe   # --help lists only this recipe's groups
  - _self_

horizon: 3
seed: 0
threads: 1              # torch intra-op threads (null: torch's default)
checkpoint: null        # a trained DDN checkpoint (best.pt or last.pt); null: train a small one first
ddn:                    # the small DDN trained when checkpoint=null (train_system, Adam)
  epochs: 30
  batch_size: 64
  lr: 1.0e-3

env:
  num_envs: 64          # parallel episodes of the collector's env (LatentPlanningEnv batch_size=[num_envs])
  reset_source: dataset # dataset (the train split's windows) | normal (N(0, I) latents: the old behaviour)
  reward: progress      # progress (GoalProgressReward, scaled by the mean start distance) | env (the env's -||x - x_g||²
                        # after each step) | env_scaled (the same / the mean start distance, TorchRL's RewardScaling)
                        # | likelihood (progress + log P of each action: the beam's likelihood score, PriorLogProbReward)
  prior_scale: 1.0      # likelihood: multiplies the log P weight that makes the return the likelihood score

policy:
  hidden: 256
  layers: 2
  step_input: true      # the Q network reads step_count (one-hot): which step of the T it is acting at

dqn:
  iterations: 60        # collector batches
  frames_per_batch: 1536  # num_envs x T x 8 episodes
  buffer_size: 50000
  batch_size: 256
  updates_per_batch: 16
  lr: 1.0e-3
  gamma: 1.0            # episodic, T steps
  double_dqn: true
  tau: 0.02             # target network soft update
  eps_start: 1.0
  eps_end: 0.05
  eps_frames: 40000     # linear epsilon annealing

eval:
  every: 10             # iterations between test-split evaluations (and after the last)
  split: test
  limit: null           # plan only the first N windows of the split (smoke runs)
  beam: true            # also plan the split with the DDN's beam planner (its checkpoint settings)
  batch_size: 256

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:
    dir: outputs/policy_in_latent_env/T${horizon}/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # refuses a directory holding another run's results (it would overwrite them)
      _target_: ddn_rl.training.rundir.RunDirCallback
      resume_key: null
  job:
    chdir: true
