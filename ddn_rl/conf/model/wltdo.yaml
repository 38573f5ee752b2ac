# WLTDO: Siamese encoder of start and goal + LSTM with a softmax over actions per step (ddn_rl/baselines/wltdo.py)
name: wltdo
latent_dim: 128
hidden_dim: 128
encoder_layers: 2
rnn_hidden: 128
rnn_layers: 1
activation: relu
dropout: 0.0
autoregressive: false
