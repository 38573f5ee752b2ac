# PDPP's protocol on COIN (MCG-NJU/PDPP, dataloader/data_load_mlp.py, the coin branch): its lists
# coin_train_70.json / coin_test_30.json (in data.split_root, default the COIN.json folder; our val is
# carved out of its train by video), COIN's step ids (778), floor start / ceil end, the annotation list's
# order, short videos padded with their first step, PDPP's seconds (before [start, start+2], after
# [end-2, end], shifted inside the video; PDPP concatenates them to 1,536-d S3D vectors:
# data.observation=custom data.frames=3 data.anchor=pdpp data.reduce=concat).
defaults:
  - coin
  - _self_

split: pdpp
segment_order: file
short_video: pad
observation: pdpp_release
