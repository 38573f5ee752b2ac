# SCHEMA's protocol (WenliangGuo/SCHEMA, utils.parse_annotation + dataset/crosstask_dataloader.py): the
# PlaTe split (cross_task_data_{True,False}.json: 2,200 / 340 videos; our val is carved out of its train),
# the 133 task-specific steps, start and end rounded with np.round (halves to even), the annotation file's
# row order, no padding (videos shorter than T give no window), observations = mean of the 3 s centred on
# the start / end second. Windows on the vendored annotations: 12,293 train+val / 2,030 test at T = 3.
defaults:
  - default
  - _self_

split: plate
vocabulary: 133
time_rounding: round_half_even
segment_order: file
observation: schema
