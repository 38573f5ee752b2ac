"""Evaluate a trained procedure-planning system on every window of the test split.

    python recipes/evaluate.py                                    # the newest training run's best checkpoint
    python recipes/evaluate.py checkpoint=outputs/train/ddn-T3/<run>/checkpoints/best.pt
    python recipes/evaluate.py split=val logger=none

Loads the checkpoint (``torch.load(weights_only=True)``), rebuilds the dataset with the options its
training run used, plans each window once (start and goal observations in, T actions out), prints a
table of SR / mAcc / mIoU with 90 % bootstrap intervals over test videos and every named metric variant,
headed by the protocol (split, vocabulary, rounding, step order, observation window, short videos,
features), the interval method and how the variants were computed; writes ``predictions.jsonl`` (with
each window's task, video, steps and seconds) and ``results.json`` (last, atomically) in the run
directory, and logs the metrics, a table of example plans in words and the per-step accuracy plot to
W&B (offline by default).
"""

from __future__ import annotations

import glob
import logging
import os
import time
import warnings
from pathlib import Path

# spinning OpenMP waits stall every parallel op when another process holds a core (docs/training.md)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
log = logging.getLogger("evaluate")

HEADLINE = ("success_rate", "mean_accuracy", "miou")


def find_checkpoint(checkpoint) -> Path:
    """A ``.pt`` file, a run directory (its best, else last, checkpoint), or the newest best.pt under outputs/train."""
    if checkpoint in (None, ""):
        pattern = hydra.utils.to_absolute_path("outputs/train/**/checkpoints/best.pt")
        found = sorted(glob.glob(pattern, recursive=True), key=os.path.getmtime)
        if not found:
            raise FileNotFoundError("checkpoint: none given and no outputs/train/**/checkpoints/best.pt found; "
                                    "train first (python recipes/train.py) or pass checkpoint=<path>")
        return Path(found[-1])
    path = Path(hydra.utils.to_absolute_path(str(checkpoint)))
    if path.is_dir():
        for name in ("best.pt", "last.pt"):
            if (path / "checkpoints" / name).is_file():
                return path / "checkpoints" / name
        raise FileNotFoundError(f"checkpoint: {path} is a directory without checkpoints/best.pt or last.pt")
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint: no such file {path}")
    return path


def training_run_config(checkpoint: Path):
    """The hydra config saved by the training run that wrote ``checkpoint`` (None if not found)."""
    saved = checkpoint.parent.parent / ".hydra" / "config.yaml"
    return OmegaConf.load(saved) if saved.is_file() else None


def make_test_data(cfg: DictConfig, checkpoint: Path, payload):
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning

    data_cfg, horizon = cfg.data, int(cfg.horizon)
    run_cfg = training_run_config(checkpoint) if cfg.data_from_run else None
    if run_cfg is not None:
        data_cfg, horizon = run_cfg.data, int(run_cfg.horizon)
        cache_root = cfg.data.get("cache_root") or data_cfg.get("cache_root")
        trained_seed = (payload.get("extra") or {}).get("seed")
        if trained_seed is not None and run_cfg.get("seed") is not None and int(run_cfg.seed) != int(trained_seed):
            raise ValueError(f"checkpoint {checkpoint}: was trained with seed {trained_seed} but its run's "
                             f"{checkpoint.parent.parent / '.hydra' / 'config.yaml'} says seed {run_cfg.seed} (another run's "
                             "config); pass data_from_run=false with the data.* options and horizon it was trained on")
    elif cfg.data_from_run:
        raise ValueError(f"checkpoint {checkpoint}: no training run config next to it "
                         f"({checkpoint.parent.parent / '.hydra' / 'config.yaml'}), so the data it was trained on are unknown; "
                         "pass data_from_run=false with the data.* options and horizon it was trained on")
    else:
        cache_root = cfg.data.get("cache_root")
    if payload["system"]["horizon"] != horizon:
        raise ValueError(f"horizon: the checkpoint plans {payload['system']['horizon']} steps but the data are for {horizon}")
    curation = CurationConfig.from_mapping({**OmegaConf.to_container(data_cfg, resolve=True), "cache_root": cache_root})
    root = hydra.utils.to_absolute_path(cache_root) if cache_root else None
    data = CrossTaskPlanning(cfg.split, horizon=horizon, config=curation, root=root, batch_size=int(cfg.batch_size))
    data.curation_config = curation  # what results.json records as the data actually used
    data.options_from = "training run config" if run_cfg is not None else "command line (data.*)"
    return data


def window_info(data, outcome):
    """Per window: task, video id, step positions and seconds (None when they cannot be matched)."""
    from ddn_rl.data.curation import describe_windows
    from ddn_rl.data.feature_sources import make_feature_source
    from ddn_rl.data.releases import load_release

    config = data.curation_config
    release = load_release(config)
    source = make_feature_source(config, release) if config.missing_features == "skip" else None
    rows = describe_windows(release, config, data.horizon, data.split, source)
    if len(rows) != data.num_windows or (outcome.video is not None and
                                         any(rows[int(w)]["episode"] != int(v) for w, v in zip(outcome.window, outcome.video))):
        log.warning("the windows of %s do not match the annotations' description; predictions.jsonl omits task/video/seconds", data)
        return None
    return [rows[int(w)] for w in outcome.window]


def example_rows(outcome, names, k: int):
    rows = []
    for i in range(min(k, len(outcome.window))):
        gt, pred = outcome.gt[i].tolist(), outcome.pred[i].tolist()
        rows.append([int(outcome.window[i]), " → ".join(names[a] for a in gt), " → ".join(names[a] for a in pred), gt == pred])
    return rows


def plot_accuracy_by_step(acc, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ddn_rl.utils.io import atomic_path

    fig, ax = plt.subplots(figsize=(4, 3))
    steps = list(range(1, len(acc) + 1))
    ax.bar(steps, [100 * a for a in acc], color="tab:blue")
    ax.set_xticks(steps)
    ax.set_xlabel("step of the plan")
    ax.set_ylabel("accuracy (%)")
    ax.set_title("accuracy by step")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return path


def check_options(cfg: DictConfig) -> None:
    """The evaluation's own options (split, sizes, seed, confidence), before anything is loaded."""
    if cfg.split not in ("test", "val"):
        raise ValueError(f"split: {cfg.split!r} is not one of ['test', 'val']")
    for key, low in (("batch_size", 1), ("bootstrap_resamples", 1), ("examples", 0), ("seed", 0)):
        if isinstance(cfg[key], bool) or not isinstance(cfg[key], int) or cfg[key] < low:
            raise ValueError(f"{key}: must be an integer >= {low}, got {cfg[key]!r}")
    if not isinstance(cfg.confidence, (int, float)) or isinstance(cfg.confidence, bool):
        raise ValueError(f"confidence: must be a number in (0, 1), got {cfg.confidence!r}")
    if not 0.0 < float(cfg.confidence) < 1.0:
        raise ValueError(f"confidence: must be in (0, 1), got {cfg.confidence}")


def load_for_evaluation(cfg: DictConfig, device):
    """``(checkpoint, system, data)``: the verified checkpoint, its system (with ``planner.*`` overrides) and the split it plans."""
    from ddn_rl.training.checkpoint import check_best, dataset_digest, load_checkpoint, load_system

    checkpoint = find_checkpoint(cfg.checkpoint)
    payload = load_checkpoint(checkpoint)  # verified: checksums of weights and state
    if checkpoint.name == "best.pt":
        check_best(checkpoint, payload)  # holds the epoch its run recorded as best
    system = load_system(checkpoint, map_location=device, payload=payload)
    planner_node = cfg.get("planner")  # null values: keep the checkpoint's option
    planner_overrides = {} if planner_node is None else {
        k: v for k, v in OmegaConf.to_container(planner_node, resolve=True).items() if v is not None}
    if planner_overrides:  # plan the same weights differently (queue form, beam width, λ ...)
        if not hasattr(system, "set_planner"):
            raise ValueError(f"planner: the {system.system_name} system has no planner options to override")
        system.set_planner(planner_overrides, prefix="planner")
    data = make_test_data(cfg, checkpoint, payload)
    if (data.obs_dim, data.num_actions) != (system.obs_dim, system.num_actions):
        raise ValueError(f"checkpoint {checkpoint} was trained on obs_dim {system.obs_dim} / {system.num_actions} actions, "
                         f"the data have {data.obs_dim} / {data.num_actions}")
    digest = dataset_digest(data)
    if payload.get("data_digest") not in (None, digest):
        if cfg.data_from_run:
            raise ValueError(f"checkpoint {checkpoint}: was trained on data {payload.get('data_digest')} but its run's config "
                             f"curates {digest} (another run's config, or the annotations/features changed); pass "
                             "data_from_run=false with the data.* options to evaluate it on other data")
        log.warning("checkpoint %s was trained on data with digest %s, evaluating on %s", checkpoint, payload.get("data_digest"), digest)
    return checkpoint, system, data


def print_report(cfg, system, data, outcome, planning, walk, uncertainty, description, plan_s: float, device) -> list:
    """The tables on stdout (planning with intervals, named variants, walkthrough, probabilistic plans) and a few
    example plans; returns the example rows."""
    from ddn_rl.evaluation.report import evaluation_note, metrics_table, plain

    name = f"{system.system_name} (T={data.horizon})"
    m, iv = planning["metrics"], planning["intervals"]
    headline = {name: {k: (m[k], *iv[k]) for k in HEADLINE}}
    variants = {name: {k: m[k] for k in m if k not in HEADLINE}}
    level = int(round(100 * float(cfg.confidence)))
    units = "videos" if planning["interval"]["method"] == "videos" else "windows"
    miou_batch = cfg.get("miou_batch_size", 32)
    print(f"\n{cfg.split} split: {outcome.gt.shape[0]} windows of {planning['interval']['num_videos'] or '?'} videos, "
          f"planned in {plan_s:.2f} s on {device}")
    print(evaluation_note(description))
    if data.feature_source.startswith("standin"):
        print(f"features: STAND-IN ({data.feature_source}: seeded renderer over the real CrossTask annotations). These numbers measure the\n"
              "pipeline on synthetic features; they are not comparable with the paper's numbers on real features.")
    else:
        print("features: real CrossTask features")
    print(f"\nProcedure planning, % with {level} % bootstrap intervals over test {units}:\n" + metrics_table(headline))
    batch_label = "mIoU (whole split as one batch)" if miou_batch is None else f"mIoU (batch of {int(miou_batch)})"
    print("\nNamed variants (docs/metrics.md), no intervals:\n" + metrics_table(variants, labels={"miou/batch": batch_label}))
    if walk is not None:
        wm, wi = walk["metrics"], walk["intervals"]
        print(f"\nWalkthrough planning, {level} % bootstrap intervals over test {units}:\n" + metrics_table(
            {name: {"hamming_distance": (wm["hamming_distance"], *wi["hamming_distance"]),
                    "pairwise_accuracy": (wm["pairwise_accuracy"], *wi["pairwise_accuracy"])}},
            fmt={"hamming_distance": plain}))
    if uncertainty is not None:
        um = uncertainty["metrics"]
        print(f"\nProbabilistic plans: the K = {uncertainty['k']} best plans per window, weights = {uncertainty['weights_description']}; "
              f"reference = {uncertainty['groups']}; KL, NLL in nats over whole plans (docs/metrics.md); no intervals:\n"
              + metrics_table({name: {k: um[k] for k in ("mode_precision", "mode_recall", "kl", "nll")}}, fmt={"kl": plain, "nll": plain}))
    examples = example_rows(outcome, data.action_names, int(cfg.examples))
    for window, gt, pred, ok in examples[:5]:
        print(f"  window {window}: {'✓' if ok else '✗'}  truth: {gt}\n{'':>{len(str(window)) + 13}}plan:  {pred}")
    return examples


def log_evaluation(cfg, run_dir: Path, system, data, planning, walk, examples, predictions: Path, plot: Path) -> None:
    """Metrics, example plans, the accuracy-by-step plot and the predictions file to the configured logger."""
    from ddn_rl.training.logging import close_logger, log_artifact, log_scalars, make_logger

    logger = make_logger(cfg.logger, run_dir, f"eval_{system.system_name}_T{data.horizon}", config=OmegaConf.to_container(cfg, resolve=True))
    try:
        log_scalars(logger, {f"{cfg.split}/{k}": v for k, v in planning["metrics"].items()})
        if walk is not None:
            log_scalars(logger, {f"{cfg.split}/walkthrough/{k}": v for k, v in walk["metrics"].items()})
        if logger is not None and type(logger).__name__ == "WandbLogger":
            import wandb

            logger.experiment.log({"example_plans": wandb.Table(columns=["window", "ground truth", "plan", "correct"], data=examples),
                                   "accuracy_by_step": wandb.Image(str(plot))})
        log_artifact(logger, predictions, name=f"predictions_{system.system_name}_T{data.horizon}", kind="predictions")
    finally:
        close_logger(logger)


def run(cfg: DictConfig) -> Path:
    from ddn_rl.data.curation import describe_protocol
    from ddn_rl.evaluation.evaluate import collect_plans, evaluate_planning, evaluate_uncertainty, evaluate_walkthrough
    from ddn_rl.evaluation.report import describe_evaluation, write_predictions, write_results
    from ddn_rl.utils.recipe import make_device

    check_options(cfg)
    device = make_device(cfg.device)
    run_dir = Path(os.getcwd())
    checkpoint, system, data = load_for_evaluation(cfg, device)

    t0 = time.perf_counter()
    outcome = collect_plans(system, data, batch_size=int(cfg.batch_size), device=device)
    plan_s = time.perf_counter() - t0
    interval = cfg.get("interval", "videos")
    miou_batch = cfg.get("miou_batch_size", 32)
    planning = evaluate_planning(outcome, confidence=float(cfg.confidence), n_resamples=int(cfg.bootstrap_resamples), seed=int(cfg.seed),
                                 interval=interval, miou_batch_size=None if miou_batch is None else int(miou_batch))
    walk = None
    if cfg.walkthrough and getattr(system, "supports_walkthrough", False):
        walk = evaluate_walkthrough(system, data, batch_size=int(cfg.batch_size), seed=int(cfg.seed), confidence=float(cfg.confidence),
                                    n_resamples=int(cfg.bootstrap_resamples), device=device, interval=interval)
    uncertainty = evaluate_uncertainty(outcome, data.num_actions, weights=cfg.get("plan_weights", "softmax"))
    description = describe_evaluation(describe_protocol(data.curation_config), planning["interval"], planning["metric_variants"])
    examples = print_report(cfg, system, data, outcome, planning, walk, uncertainty, description, plan_s, device)

    predictions = write_predictions(run_dir / "predictions.jsonl", outcome.window, outcome.gt, outcome.pred, data.action_names,
                                    window_info=window_info(data, outcome))
    plot = plot_accuracy_by_step(planning["accuracy_by_step"], run_dir / "accuracy_by_step.png")
    log_evaluation(cfg, run_dir, system, data, planning, walk, examples, predictions, plot)
    config = OmegaConf.to_container(cfg, resolve=True)
    config["data"] = {**data.curation_config.to_dict(), "cache_root": cfg.data.get("cache_root")}  # the data actually used
    results = {
        "checkpoint": str(checkpoint),
        "system": system.system_name,
        "split": cfg.split,
        "horizon": data.horizon,
        "feature_source": data.feature_source,
        "evaluation": description,
        "data": {"options": data.curation_config.to_dict(), "options_from": data.options_from,
                 "cache_path": str(data.cache_path), "windows": int(data.num_windows)},
        "data_report": data.report,
        "planner": (getattr(system, "config", None) or {}).get("planner"),
        "planning": planning,
        "uncertainty": uncertainty,
        "walkthrough": walk,
        "plan_seconds": plan_s,
        "predictions": str(predictions),
        "config": config,
    }
    path = write_results(run_dir / "results.json", results)
    print(f"\npredictions: {predictions}\nresults: {path}")
    return path


@hydra.main(config_path="../configs", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
