# TorchRL MLFlowLogger: a file store under <run dir>/mlruns, artifacts under <run dir>/mlartifacts
# (`MLFLOW_ALLOW_FILE_STORE=true mlflow ui --backend-store-uri <run dir>/mlruns`); the experiment is `project`,
# the run carries a `group` tag. Optional: pip install 'ddn_rl[mlflow]' (docs/training.md, "Logging").
backend: mlflow
project: ddn_rl
group: null
exp_name: null
tags: []
