# DDN as the paper states it (Chang et al., ECCV 2020): Fig. 2c training (T gets P's predicted action, P the
# predicted state), alpha = 0.001, and Algorithm 1's beams ranked by the distance to the goal alone.
name: ddn_paper
latent_dim: 128
hidden_dim: 128          # hidden units of f and T
encoder_layers: 2        # linear layers of f
forward_layers: 2        # linear layers of T
activation: relu
learned_variance: false  # T's Gaussian: fixed unit variance (L_T = squared error) or learned
residual: false          # T predicts x + delta instead of x'
prior_hidden: 128        # GRU units of P
prior_layers: 2
decoder_layers: 1        # linear layers of h
prior_head: decoder      # P predicts a latent action, decoded by h (the paper)
use_forward_dynamics: true
use_conjugate_dynamics: true
loss:
  alpha: 0.001
  prior_weight: 1.0
  reconstruction_weight: 1.0
  action_input: hard       # P's predicted action (argmax, straight-through)
  state_input: predicted   # T's predicted state (Fig. 2c)
  detach_target: false
  rollout_weight: 0.0
  goal_contrast_weight: 0.0
  goal_contrast_negatives: 16
  latent_reg_weight: 0.0
  action_contrast_weight: 0.0  # T as a classifier of observed transitions: the true action explains f(o_{t+1}) best
  action_contrast_negatives: 0  # other actions per transition (0: all)
  diagnostics: true
planner:
  type: beam
  beam_width: 20
  score: distance          # -||x - x_g||^2 alone (lambda = 0)
  prior_weight: 0.0
