# PDPP's protocol on NIV (MCG-NJU/PDPP, dataloader/data_load_mlp.py, the NIV branch): its lists train70.json /
# test30.json (in data.split_root, default the NIV folder; our val is carved out of its train by video),
# floor start / ceil end, the steps in file order, short videos padded with their first step, PDPP's
# seconds (before [start, start+2], after [end-2, end], shifted inside the video).
defaults:
  - niv
  - _self_

split: pdpp
segment_order: file
short_video: pad
observation: pdpp_release
