# @package _global_
# A quick comparison (a pipeline check, not findings): a fifth of the videos, 3 epochs, still 3 seeds and both
# horizons, so both tables come with intervals. The diffusion planner is narrowed here (hidden 32, two U-Net
# levels instead of three, 4 samples a query): at its full width it was 75 % of this preset's job time
# (benchmarks/results/compare_time.json), and at hidden 32 with three levels still 24 % (docs/planning.md).
seeds: [0, 1, 2]
horizons: [3, 4]
optim:
  epochs: 3
  val_every: 3
data:
  video_fraction: 0.2
  min_videos_per_task: 15   # NIV (~30 videos a task) keeps half; every CrossTask task has >= 86, so 0.2 rules there
model_overrides:
  diffusion: {hidden_dim: 32, dim_mults: [1, 2], num_samples: 4}
