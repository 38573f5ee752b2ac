# Visual Ordering (walkthrough only): "is clip j right after clip i?" classifier + greedy order (ddn_rl/baselines/visual_ordering.py)
name: visual_ordering
latent_dim: 128
hidden_dim: 128
encoder_layers: 2
head_layers: 2
activation: relu
balance_classes: true
