# TorchRL TensorboardLogger: event files under <run dir>/tensorboard/<exp>/ (`tensorboard --logdir <run dir>/tensorboard`).
# Optional: pip install 'ddn_rl[tensorboard]'; without the package the recipe stops with that hint (exit status 2).
backend: tensorboard
exp_name: null
