# Curate (or load from the cache) the procedure-planning windows of every split, print the report and
# where the cache lives:  python recipes/curate.py [data=plate] [horizon=6] [data.split=random ...]
defaults:
  - data: default       # curation options (configs/data/default.yaml) + data.cache_root
  - override hydra/help: recipe   # --help lists only this recipe's groups
  - _self_

horizon: 3              # T: steps per window (the cache is keyed by it)
progress: true          # tqdm bar while curating
count_only: false       # print the window counts per split from the annotations alone (no features, no cache)

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:
    dir: outputs/curate/T${horizon}/${now:%Y-%m-%d_%H-%M-%S-%f}
  job:
    chdir: true         # relative paths in data.* are resolved against the launch directory
