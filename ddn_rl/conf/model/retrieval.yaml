# Retrieval-Based (RB): copy the actions of the nearest training window (ddn_rl/baselines/retrieval.py)
name: retrieval
distance: l2            # l2 (squared Euclidean) | cosine, on the concatenated [start, goal] features
standardize: true       # per-dimension z-scores with training statistics
chunk_size: 4096        # index rows per distance matrix (memory ~ batch x chunk_size)
index_dtype: float32    # float16 halves the index memory
walkthrough_index: true # also store each window's clips, for order()
max_exact_clips: 6      # exact clip assignment up to this many middle clips, greedy beyond
num_plans: 20          # K nearest windows whose plans (weights 1/K) the probabilistic metrics score
