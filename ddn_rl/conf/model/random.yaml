# Random: uniform actions / uniform walkthrough orders (ddn_rl/baselines/random.py)
name: random
seed: 0
num_plans: 20           # K uniform plans per window (weights 1/K) for the probabilistic metrics; the first is the plan
