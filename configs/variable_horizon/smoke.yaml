# @package _global_
# Seconds: the end-to-end test's settings (a handful of videos, two lengths, one epoch, small models).
t_min: 3
t_max: 4
batch_size: 32
n_resamples: 50
optim:
  epochs: 1
  val_batch_size: 256
data:
  max_videos: 40
model_overrides:
  retrieval: {walkthrough_index: false}
  ddn: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
  ddn_no_t: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
stop_head: {epochs: 1}
length_head: {epochs: 1}
