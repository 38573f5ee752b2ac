# UAAA: RNN-HMM recogniser of the start's action + goal-conditioned autoregressive GRU (ddn_rl/baselines/uaaa.py)
name: uaaa
latent_dim: 128
hidden_dim: 128
encoder_layers: 2
rnn_hidden: 128
rnn_layers: 2
recognizer_hidden: 128
frame_dim: null          # width of one frame; null = the observation width (or the width of observation_frames)
stay_prob: 0.9           # HMM self-transition probability between frames
transition_smoothing: 1.0
activation: relu
frames_key: observation_frames
