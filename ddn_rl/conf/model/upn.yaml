# UPN: latent dynamics over softmax-relaxed actions, gradient-descent planner, imitation through it (ddn_rl/baselines/upn.py)
name: upn
latent_dim: 128
hidden_dim: 128
encoder_layers: 2
dynamics_layers: 2
activation: relu
inner_steps: 5          # unrolled gradient steps of the inner planner
inner_lr: 1.0           # initial inner step size
learn_inner_lr: true
temperature: 1.0
plan_loss: squared      # squared | huber
