"""Sweep the planning horizon: train (or load) DDN and the retrieval baseline for T = 3 … 6, plan the
test split, and plot SR, mAcc and mIoU against T (the paper's bar plot); systems that return their K
best plans also get the probabilistic metrics (ModePrec, ModeRec, KL, NLL) per T.

    python recipes/sweep_horizon.py
    python recipes/sweep_horizon.py horizons=[3,4] epochs=5 logger=none
    python recipes/sweep_horizon.py 'checkpoints={ddn: {3: outputs/train/ddn-T3/<run>/checkpoints/best.pt}}'

Writes ``horizon_sweep.png``, ``horizon_sweep.md`` and ``results.json`` (last, atomically) in the
run directory, and logs the metrics, the numbers as a table (``horizon_sweep``) and the plot
(``horizon_sweep_plot``) to W&B (offline by default). The tables and
results.json state the protocol, the interval method (90 % bootstrap over test videos; for the
probabilistic metrics, recomputed on each resample) and the metric variants.
"""

from __future__ import annotations

import logging
import os
import warnings
from pathlib import Path

# spinning OpenMP waits stall every parallel op when another process holds a core (docs/training.md)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ddn_rl.utils.config import config_mapping  # noqa: E402
from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
log = logging.getLogger("sweep_horizon")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "sweep_horizon.yaml"

METRICS = ("success_rate", "mean_accuracy", "miou")
UNCERTAINTY_METRICS = ("mode_precision", "mode_recall", "kl", "nll", "kl/pdpp", "nll/pdpp")


def run(cfg: DictConfig) -> Path:
    from ddn_rl.pipeline import make_splits, model_config, train_and_evaluate
    from ddn_rl.training.dashboard import log_results_table
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig, describe_protocol
    from ddn_rl.utils.config import build_config
    from ddn_rl.evaluation.report import describe_evaluation, evaluation_note, metrics_table, plain, write_results
    from ddn_rl.training.logging import close_logger, log_scalars, make_logger
    from ddn_rl.utils.io import atomic_write_text
    from ddn_rl.pipeline import check_system_names
    from ddn_rl.training.rundir import check_owner
    from ddn_rl.utils.recipe import check_recipe_config, make_device

    check_recipe_config(cfg, CONFIG_FILE)
    if any(isinstance(h, bool) or not isinstance(h, int) for h in cfg.horizons):
        raise ValueError(f"horizons: must be a non-empty list of integers >= 1, got {list(cfg.horizons)}")
    horizons = [int(h) for h in cfg.horizons]
    if not horizons or min(horizons) < 1:
        raise ValueError(f"horizons: must be a non-empty list of integers >= 1, got {list(cfg.horizons)}")
    systems = list(cfg.systems)
    if not systems:
        raise ValueError("systems: empty")
    check_system_names(systems, "systems")
    device = make_device(cfg.device)
    run_dir = Path(os.getcwd())
    check_owner(run_dir, None, None, resumable=False)  # another run's results.json is never overwritten
    root = cfg.data.get("cache_root")
    root = hydra.utils.to_absolute_path(root) if root else None
    checkpoints = config_mapping(cfg, "checkpoints", "{system: {T: path}}")
    overrides = config_mapping(cfg, "model_overrides", "{system: {key: value}}")
    for name, per_horizon in checkpoints.items():
        if not isinstance(per_horizon, dict):
            raise ValueError(f"checkpoints.{name}: expected {{T: path}}, got {per_horizon!r}")
    optim = {**OmegaConf.to_container(cfg.optim, resolve=True), "epochs": int(cfg.epochs)}
    logger = make_logger(cfg.logger, run_dir, "sweep_horizon", config=OmegaConf.to_container(cfg, resolve=True))
    records, curves, feature_source = [], {s: {} for s in systems}, None
    probabilistic = {s: {} for s in systems}  # {system: {T: {metric: (value, low, high)}}} where it returns K plans
    try:
        for horizon in horizons:
            splits = make_splits(cfg.data, horizon, int(cfg.batch_size), cache_root=root, progress=bool(cfg.progress))
            feature_source = splits["test"].feature_source
            for name in systems:
                ckpt = (checkpoints.get(name) or {}).get(horizon) or (checkpoints.get(name) or {}).get(str(horizon))
                rec = train_and_evaluate(
                    name, model_config(name, overrides.get(name)), optim, splits, horizon, run_dir / f"T{horizon}" / name,
                    seed=int(cfg.seed), device=device, checkpoint=hydra.utils.to_absolute_path(ckpt) if ckpt else None,
                    eval_batch_size=int(cfg.eval_batch_size), confidence=float(cfg.confidence),
                    n_resamples=int(cfg.n_resamples), progress=bool(cfg.progress),
                )
                records.append(rec)
                m, iv = rec["planning"]["metrics"], rec["planning"]["intervals"]
                curves[name][horizon] = {k: (m[k], *iv[k]) for k in METRICS}
                log_scalars(logger, {f"T{horizon}/{name}/{k}": m[k] for k in METRICS})
                line = "  ".join(f"{k} {100 * m[k]:.2f}" for k in METRICS)
                if "uncertainty" in rec:
                    um, ui = rec["uncertainty"]["metrics"], rec["uncertainty"]["intervals"]
                    probabilistic[name][horizon] = {k: (um[k], *ui[k]) for k in UNCERTAINTY_METRICS}
                    log_scalars(logger, {f"T{horizon}/{name}/uncertainty/{k}": um[k] for k in UNCERTAINTY_METRICS})
                    line += f"  mode_precision {100 * um['mode_precision']:.2f}  mode_recall {100 * um['mode_recall']:.2f}  kl {um['kl']:.2f}"
                print(f"T={horizon} {name}: {line}")
        title = f"{'stand-in (' + feature_source + ')' if feature_source.startswith('standin') else 'real'} CrossTask features"
        plot = log_results_table(logger, "horizon_sweep", curves, METRICS, title=title, plot_path=run_dir / "horizon_sweep.png")
        divergence_fmt = {k: plain for k in UNCERTAINTY_METRICS if k.startswith(("kl", "nll"))}
        tables = []
        for h in horizons:
            table = f"## T = {h}\n\n" + metrics_table({s: curves[s][h] for s in systems}, metrics=METRICS)
            rows = {s: probabilistic[s][h] for s in systems if h in probabilistic[s]}
            if rows:
                k = sorted({r["uncertainty"]["k"] for r in records if r["horizon"] == h and "uncertainty" in r})
                table += (f"\n\nProbabilistic plans (K = {', '.join(map(str, k))} plans per window: a planner's K best, weighted "
                          "by the softmax of their scores, retrieval's K nearest windows 1/K each; reference = the test windows with the same first and last action; "
                          "ModePrec, ModeRec in %, KL, NLL in nats, (release) = the PDPP/SCHEMA formula; intervals recomputed "
                          "on each resample of test videos):\n\n" + metrics_table(rows, metrics=UNCERTAINTY_METRICS, fmt=divergence_fmt))
            tables.append(table)
        first = records[0]["planning"]
        description = describe_evaluation(describe_protocol(build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)), first["interval"],
                                          first["metric_variants"])
        md = atomic_write_text(run_dir / "horizon_sweep.md", f"# Horizon sweep ({title})\n\n" + evaluation_note(description)
                               + f"\n\nCells: % [{int(round(100 * float(cfg.confidence)))} % interval over that T's test videos].\n\n"
                               + "\n\n".join(tables) + "\n")
    finally:
        close_logger(logger)
    print("\n" + md.read_text())
    path = write_results(run_dir / "results.json", {"feature_source": feature_source, "evaluation": description,
                                                   "records": records, "plot": str(plot),
                                                   "config": OmegaConf.to_container(cfg, resolve=True)})
    print(f"plot: {plot}\nresults: {path}")
    return path


@hydra.main(config_path="../configs", config_name="sweep_horizon", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
