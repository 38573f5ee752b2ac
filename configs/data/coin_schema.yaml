# SCHEMA's protocol on COIN (WenliangGuo/SCHEMA, dataset/coin_dataloader.py): P3IV's lists coin_train.json /
# coin_valid.json (in data.split_root, default the COIN.json folder; our val is carved out of its train by
# video), COIN's step ids (778), start and end truncated (int()), the annotation list's order, no padding,
# observations = mean of the 3 s centred on the start / end second (M = 2).
defaults:
  - coin
  - _self_

split: p3iv
time_rounding: floor
segment_order: file
observation: schema
