# Diffusion planner, PDPP-style (Wang et al., CVPR 2023): a 1-D temporal U-Net denoises the one-hot plan
# conditioned on the task class and the start/goal observations (ddn_rl/baselines/diffusion.py, docs/baselines.md)
name: diffusion
num_tasks: 18            # task classes (CrossTask's 18 primary tasks); 0 = no task condition and no classifier
hidden_dim: 128          # U-Net width of the first level (PDPP: 256)
dim_mults: [1, 2, 4]     # widths of the U-Net levels as multiples of hidden_dim (PDPP: 1, 2, 4)
kernel_size: 3
diffusion_steps: 200     # PDPP: 200
schedule: cosine         # cosine (PDPP) | linear
sampling_steps: 10       # DDIM jumps at inference (PDPP: 10)
ddim_eta: 0.0            # DDIM noise (0: deterministic given the starting noise)
num_samples: 10          # plans sampled per query: plans [B, K, T] for the probabilistic metrics
selection: mode          # plan = the most frequent sampled plan (mode) or the first sample (first)
endpoint_weight: 10.0    # weight of the first and last step in the denoising loss (PDPP: 10)
task_hidden: 256         # task classifier MLP on [start, goal]
task_layers: 2
task_weight: 1.0
activation: relu
standardize: true        # observations as z-scores of the training statistics
suffix_prob: 0.0         # probability of training a batch on a random suffix of its windows (closed-loop replanning)
seed: 0                  # the sampling stream (the comparison sets it per seed)
