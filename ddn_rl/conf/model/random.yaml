# Random: uniform actions / uniform walkthrough orders (ddn_rl/baselines/random.py)
name: random
seed: 0
