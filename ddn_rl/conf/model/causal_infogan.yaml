# Causal InfoGAN (walkthrough only): GAN over consecutive clip pairs with a latent transition model (ddn_rl/baselines/causal_infogan.py)
name: causal_infogan
code_dim: 8
noise_dim: 16
hidden_dim: 128
layers: 2
activation: leaky_relu
mi_weight: 1.0
min_std: 0.05
standardize: true
pairs_per_window: 1     # real consecutive pairs drawn per window and step (0 = all T)
spectral_norm: true     # spectral normalisation of the discriminator's layers
instance_noise: 0.0     # Gaussian noise std added to D's inputs (standardised units)
label_smoothing: 0.0    # one-sided: real pairs labelled 1 - label_smoothing
generator_noise: true   # G's output = MLP(s, z) + learned per-dimension Gaussian residual
