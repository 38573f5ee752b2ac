# @package _global_
# Seconds: the end-to-end test's settings (a handful of videos, one epoch, one seed, small models).
seeds: [0]
batch_size: 32
n_resamples: 50
optim:
  epochs: 1
  val_batch_size: 256
data:
  max_videos: 40
model_overrides:
  diffusion: {hidden_dim: 16, dim_mults: [1, 2], task_hidden: 16, num_samples: 4, suffix_prob: 0.5}
  ddn: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
  ddn_no_t: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
