# Train one procedure-planning system:  python recipes/train.py [key=value ...]
# (docs/training.md lists every key; the paper's schedule is `epochs=200`.)
defaults:
  - data: default       # curation options (configs/data/default.yaml) + data.cache_root
  - model: ddn          # ddn | ddn_paper | ddn_no_t | ddn_no_p | any baseline of ddn_rl/conf/model/
  - optim: default      # Adam 1e-4, ReduceLROnPlateau(0.5, 5), model selection, early stopping
  - logger: wandb       # wandb (offline by default) | csv | none
  - override hydra/help: recipe   # --help lists only this recipe's groups
  - _self_

horizon: 3              # T: steps per plan; the data are curated for it (cached per horizon)
seed: 0
device: auto            # auto = cuda when available, else cpu; or cpu / cuda / cuda:1
resume: null            # a checkpoint (or a run directory) to continue from
epochs: 40              # the default run fits in 10 minutes on this 2-core CPU (docs/training.md); paper: 200
batch_size: 256         # global batch (split evenly across ranks under torchrun)
progress: true          # tqdm bar: epoch, losses, validation accuracy
threads: null           # torch intra-op threads; null = torch's default (one per core). On a CPU that
                        # other jobs share, threads=1 avoids OpenMP oversubscription (much faster then)

hydra:
  searchpath:           # the model presets and structured configs the package ships (ddn_rl/conf)
    - pkg://ddn_rl.conf
  run:                  # microseconds: runs started together get their own directories; a run also
                        # locks its directory (run.lock, docs/reliability.md) and refuses another run's
    dir: outputs/train/${model.name}-T${horizon}/${now:%Y-%m-%d_%H-%M-%S-%f}
  callbacks:
    run_dir:            # claims the run directory before hydra writes .hydra/ into it
      _target_: ddn_rl.training.rundir.RunDirCallback
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S-%f}
    subdir: ${hydra.job.num}
  job:
    chdir: true
