# @package _global_
# Seconds: the end-to-end test's settings (a handful of videos, one epoch, one seed, small models).
seeds: [0]
horizons: [3]
batch_size: 32
n_resamples: 50
optim:
  epochs: 1
  val_batch_size: 256
logger:
  backend: none
data:
  max_videos: 40
model_overrides:
  wltdo: {latent_dim: 16, hidden_dim: 16, rnn_hidden: 16}
  uaaa: {latent_dim: 16, hidden_dim: 16, rnn_hidden: 16, recognizer_hidden: 16}
  upn: {latent_dim: 16, hidden_dim: 16, inner_steps: 2}
  diffusion: {hidden_dim: 16, dim_mults: [1, 2], task_hidden: 16, num_samples: 4}
  visual_ordering: {latent_dim: 16, hidden_dim: 16}
  causal_infogan: {code_dim: 4, noise_dim: 4, hidden_dim: 32}
  ddn: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
  ddn_no_t: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
  ddn_no_p: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
  ddn_paper: {latent_dim: 16, hidden_dim: 16, prior_hidden: 16}
