# SCHEMA's protocol on NIV (WenliangGuo/SCHEMA, dataset/niv_dataloader.py): its lists niv_train.json /
# niv_valid.json (in data.split_root, default the NIV folder; our val is carved out of its train by video),
# start and end truncated (int()), the csv rows' order (its json lists them as the files do), no padding,
# observations = mean of the 3 s centred on the start / end second (M = 2).
defaults:
  - niv
  - _self_

split: schema
time_rounding: floor
segment_order: file
observation: schema
