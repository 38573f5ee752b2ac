# PDPP's protocol (MCG-NJU/PDPP, dataloader/data_load_mlp.py): its video lists (train_list.json /
# test_list.json; our val is carved out of its train by video, so train + val = PDPP's train), 105 merged
# actions, floor start / ceil end, the annotation file's row order (not sorted by time), videos shorter than
# T padded with their first step, and PDPP's seconds: before = [start, start+2], goal/after = [end-2, end],
# shifted inside the video. PDPP concatenates the 3 s (9600-d); this preset averages them (3200-d, the width
# every system here is built for): data.observation=custom data.frames=3 data.anchor=pdpp data.reduce=concat
# gives PDPP's 9600-d vectors. Windows on the vendored annotations: 11,024 train+val / 4,619 test at T = 3,
# 9,336 / 3,929 at T = 4 (tests/test_protocols.py).
defaults:
  - default
  - _self_

split: pdpp
segment_order: file
short_video: pad
observation: pdpp_release
