# @package _global_
# A quick comparison (< 5 min on 2 CPU cores, curation of the subset included): a fifth of the videos,
# 3 epochs, still 3 seeds and both horizons, so both tables come with intervals.
seeds: [0, 1, 2]
horizons: [3, 4]
optim:
  epochs: 3
  val_every: 3
data:
  video_fraction: 0.2
  min_videos_per_task: 15   # NIV (~30 videos a task) keeps half; every CrossTask task has >= 86, so 0.2 rules there
