# Curation options (ddn_rl.data.curation.CurationConfig; docs/data.md explains each and its default).
# Every field is here; other data presets (data=pdpp, data=schema, data=plate, data=random, data=real) start from
# this file and override a few. Hydra checks it against its structured config, data/base
# (ddn_rl.data.curation.DataConfig, registered by ddn_rl.conf): a key it lacks or a value of the wrong type is
# refused while the config is composed. Recipes build the curation options with
# build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS) (the values are checked there).
defaults:
  - base
  - _self_

annotations_root: null    # CrossTask release root (official layout); null = the copy vendored in ddn_rl/assets
split: pdpp               # pdpp (1,943/805 video lists) | plate (2,200/340) | random (seeded 70/30 by video)
                          # | p3iv (P3IV's seeded 70/30 split of the windows, not videos; data=p3iv)
split_seed: 0             # seed of the random split and of the validation carve-out
val_fraction: 0.1         # share of each task's TRAIN videos held out as `val` (by video; test untouched)
vocabulary: 105           # 105 merged actions | 133 task-specific steps
time_rounding: floor_ceil # floor_ceil: start=floor, end=ceil (PDPP, PlaTe) | round (halves up) | round_half_even (np.round, SCHEMA)
                          # | floor: both truncated (P3IV)
segment_order: time       # a video's steps sorted by start time | file: the annotation file's row order (PDPP, SCHEMA)
observation: pdpp         # pdpp: 3 s from the step start / the 3 s before its end [end-3, end-1], mean -> 3200-d
                          # pdpp_release: PDPP's seconds (after = [end-2, end], shifted inside the video)
                          # schema: mean of the 3 s centred on the boundary | p3iv: the same, shifted inside
                          # the video at its end | custom: frames/anchor/reduce
frames: null              # custom only: seconds per observation
anchor: null              # custom only: inside | pdpp | center | outside | p3iv
reduce: null              # custom only: mean | max (3200-d) | concat (3200 * frames)
short_video: drop         # a video with fewer than T steps: drop | pad (repeat its first step, PDPP)
                          # | drop_at_most_t (also a video of exactly T steps, P3IV)
features: standin         # standin (seeded renderer, docs/standin_features.md) | real | standin_v2 (object-state renderer)
features_root: null       # real: the folder that holds crosstask_features/<vid>.npy
standin_seed: 0           # seed of the stand-in renderer
missing_features: error   # a video without a feature file: error | skip (counted in the report)
keep_frames: false        # also store the un-reduced frames as observation_frames [frames, 3200]
batch_frames: all         # with keep_frames: all (every step's frames in a batch) | start (the first observation's
                          # alone, start_observation_frames; UAAA reads no other). Not a curation option
video_fraction: 1.0       # keep this share of each task's videos (fixed nested subset; benchmarks)
min_videos_per_task: 0    # with video_fraction < 1: at least this many of each task's videos (small datasets)
max_videos: null          # keep at most this many videos (same fixed order; smoke runs)
cache_root: null          # where curated datasets are cached; null = $DDN_RL_CACHE or ~/.cache/ddn_rl
# Other datasets and feature layouts (docs/data.md: COIN, NIV, S3D features); data=coin and data=niv set them.
# There: split official | pdpp | p3iv | random (COIN), pdpp | schema | p3iv | random (NIV); vocabulary 778 (COIN)
# | 48 (NIV); time_rounding also floor (int(): SCHEMA and P3IV on COIN/NIV); features also s3d (any dataset).
dataset: crosstask        # crosstask | coin (the folder holding COIN.json) | niv (the folder holding csvs/)
split_root: null          # coin/niv: the folder holding the peers' split files; null = annotations_root
feature_dim: null         # features=s3d only: width of one second of S3D features; null = 512
