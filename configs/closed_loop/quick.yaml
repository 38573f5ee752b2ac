# @package _global_
# A quick closed-loop run: a fifth of the videos, 3 epochs, one seed.
seeds: [0]
optim:
  epochs: 3
  val_every: 3
data:
  video_fraction: 0.2
  min_videos_per_task: 15   # NIV (~30 videos a task) keeps half; every CrossTask task has >= 86, so 0.2 rules there
