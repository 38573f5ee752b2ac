"""Evaluate a trained procedure-planning system on every window of the test split.

    python recipes/evaluate.py                                    # the newest best.pt of outputs/train, multirun/train
    python recipes/evaluate.py checkpoint=outputs/train/ddn-T3/<run>/checkpoints/best.pt
    python recipes/evaluate.py split=val logger=none

Loads the checkpoint (``torch.load(weights_only=True)``), rebuilds the dataset with the options its
training run used, plans each window once (start and goal observations in, T actions out), prints a
table of SR / mAcc / mIoU with 90 % bootstrap intervals over test videos and every named metric variant,
headed by the protocol (split, vocabulary, rounding, step order, observation window, short videos,
features), the interval method and how the variants were computed; writes ``predictions.jsonl`` (with
each window's task, video, steps and seconds) and ``results.json`` (last, atomically) in the run
directory, and logs the metrics, a table of example plans in words, the per-step accuracy plot and the
most-missed actions to W&B (offline by default), in the training run's group, with the checkpoint as
the run's input artifact (lineage). It says which checkpoint it plans with (path, training config
digest, data digest) and shows a progress bar while planning.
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

from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
log = logging.getLogger("evaluate")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "evaluate.yaml"

HEADLINE = ("success_rate", "mean_accuracy", "miou")
#: example plans printed (the logger's table holds ``examples`` of them)
PRINTED_EXAMPLES = 5


#: where ``checkpoint=null`` looks for the newest ``best.pt``: the training recipe's runs and its ``-m`` sweeps
DEFAULT_SEARCH = ("outputs/train", "multirun/train")


def find_checkpoint(checkpoint) -> Path:
    """A ``.pt`` file, a run directory (its best, else last, checkpoint), or the newest best.pt under
    outputs/train or multirun/train (:data:`DEFAULT_SEARCH`)."""
    if checkpoint in (None, ""):
        found = sorted((path for folder in DEFAULT_SEARCH for path in
                        glob.glob(hydra.utils.to_absolute_path(f"{folder}/**/checkpoints/best.pt"), recursive=True)),
                       key=os.path.getmtime)
        if not found:
            raise FileNotFoundError(f"checkpoint: none given and no {' or '.join(f + '/**/checkpoints/best.pt' for f in DEFAULT_SEARCH)} "
                                    "found; train first (python recipes/train.py) or pass checkpoint=<path>")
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
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.utils.config import build_config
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
    curation = build_config(CurationConfig, {**OmegaConf.to_container(data_cfg, resolve=True), "cache_root": cache_root}, "data", ignore=NON_CURATION_KEYS)
    root = hydra.utils.to_absolute_path(cache_root) if cache_root else None
    data = CrossTaskPlanning(cfg.split, horizon=horizon, config=curation, root=root, batch_size=int(cfg.batch_size),
                             batch_frames=data_cfg.get("batch_frames", "all"))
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


def plans_of(outcome) -> dict:
    """The ``pred`` / ``gt`` / ``window`` / ``task`` / ``video`` arrays of a planning outcome (what the dashboards take)."""
    return {"pred": outcome.pred, "gt": outcome.gt, "window": outcome.window, "task": outcome.task, "video": outcome.video}


class ProgressWindows:
    """``data`` whose ``iter_windows`` advances a tqdm bar by each batch's windows once it has been planned
    (the next batch asked for, or the end); everything else is ``data``'s."""

    def __init__(self, data, desc: str, enabled: bool = True):
        from tqdm.auto import tqdm

        self._data = data
        self.bar = tqdm(total=int(data.num_windows), desc=desc, unit="window", dynamic_ncols=True, disable=not enabled)

    def __getattr__(self, name):
        return getattr(self._data, name)

    def iter_windows(self, *args, **kwargs):
        for batch in self._data.iter_windows(*args, **kwargs):
            yield batch
            self.bar.update(int(batch.shape[0]))

    def close(self) -> None:
        self.bar.close()


def describe_checkpoint(checkpoint: Path, payload, searched: bool) -> dict:
    """Which checkpoint an evaluation plans with: path, epoch, training config digest, data digest."""
    from ddn_rl.training.checkpoint import held_epoch, training_config_digest

    return {"path": str(checkpoint), "epoch": held_epoch(payload), "system": payload["system"]["name"],
            "training_config_digest": training_config_digest(payload), "data_digest": payload.get("data_digest"),
            "how": f"the newest best.pt under {' and '.join(DEFAULT_SEARCH)}: pass checkpoint=<path> to choose" if searched
            else "given as checkpoint="}


def check_options(cfg: DictConfig) -> None:
    """The evaluation's own options (top-level keys, split, sizes, seed, confidence, interval), before anything is loaded."""
    from ddn_rl.utils.recipe import check_recipe_config, check_run_options

    check_recipe_config(cfg, CONFIG_FILE)
    if cfg.split not in ("test", "val"):
        raise ValueError(f"split: {cfg.split!r} is not one of ['test', 'val']")
    check_run_options(cfg, {"batch_size": 1, "bootstrap_resamples": 1, "examples": 0, "seed": 0}, nullable=("miou_batch_size",))
    if cfg.get("plan_weights", "auto") not in ("auto", "softmax", "uniform"):
        raise ValueError(f"plan_weights: {cfg.plan_weights!r} is not one of ['auto', 'softmax', 'uniform']")
    if cfg.get("interval", "videos") not in ("videos", "windows"):  # checked again where the intervals are drawn
        raise ValueError(f"interval: {cfg.interval!r} is not one of 'videos', 'windows'")


def load_for_evaluation(cfg: DictConfig, device):
    """``(checkpoint, system, data, described)``: the verified checkpoint, its system (with ``planner.*``
    overrides), the split it plans, and :func:`describe_checkpoint` (printed before anything is planned)."""
    from ddn_rl.training.checkpoint import check_best, dataset_digest, load_checkpoint, load_system

    checkpoint = find_checkpoint(cfg.checkpoint)
    payload = load_checkpoint(checkpoint)  # verified: checksums of weights and state
    if checkpoint.name == "best.pt":
        check_best(checkpoint, payload)  # holds the epoch its run recorded as best
    described = describe_checkpoint(checkpoint, payload, searched=cfg.checkpoint in (None, ""))
    print(f"checkpoint: {checkpoint} ({described['how']})\n  {described['system']}, epoch {described['epoch']}, "
          f"training config digest {described['training_config_digest']}, data digest {described['data_digest']}", flush=True)
    system = load_system(checkpoint, map_location=device, payload=payload)
    planner_node = cfg.get("planner")  # null values: keep the checkpoint's option
    planner_overrides = {} if planner_node is None else {
        k: v for k, v in OmegaConf.to_container(planner_node, resolve=True).items() if v is not None}
    if planner_overrides:  # plan the same weights differently (queue form, beam width, λ ...)
        if not hasattr(system, "set_planner"):
            raise ValueError(f"planner: the {system.system_name} system has no planner options to override")
        system.set_planner(planner_overrides, prefix="planner")
    if cfg.get("plan_samples") is not None:
        if not hasattr(system, "set_plan_samples"):
            raise ValueError(f"plan_samples: the {system.system_name} system cannot sample plans (DDN systems with P can)")
        system.set_plan_samples(cfg.plan_samples, prefix="plan_samples")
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
    return checkpoint, system, data, described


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
    cumulative = planning["metric_variants"].get("miou/cumulative_batch_size")
    cumulative_label = "mIoU (cumulative, whole split)" if cumulative is None else f"mIoU (cumulative, batch of {int(cumulative)})"
    print("\nNamed variants (docs/metrics.md), no intervals:\n"
          + metrics_table(variants, labels={"miou/batch": batch_label, "miou/cumulative": cumulative_label}))
    if walk is not None:
        wm, wi = walk["metrics"], walk["intervals"]
        print(f"\nWalkthrough planning, {level} % bootstrap intervals over test {units}:\n" + metrics_table(
            {name: {"hamming_distance": (wm["hamming_distance"], *wi["hamming_distance"]),
                    "pairwise_accuracy": (wm["pairwise_accuracy"], *wi["pairwise_accuracy"])}},
            fmt={"hamming_distance": plain}))
    if uncertainty is not None:
        um, ui = uncertainty["metrics"], uncertainty["intervals"]
        keys = ("mode_precision", "mode_recall", "kl", "nll", "kl/pdpp", "nll/pdpp")
        print(f"\nProbabilistic plans: the K = {uncertainty['k']} best plans per window, weights = {uncertainty['weights_description']}; "
              f"reference = {uncertainty['groups']}; KL, NLL in nats over whole plans, /pdpp = the release formula "
              f"(docs/metrics.md); {level} % intervals: {uncertainty['interval']['description']}:\n"
              + metrics_table({name: {k: (um[k], *ui[k]) for k in keys}},
                              fmt={k: plain for k in keys if k.startswith(("kl", "nll"))}))
    from ddn_rl.evaluation.summaries import example_plans

    _, examples = example_plans(outcome.pred, outcome.gt, data.action_names, window=outcome.window, k=min(PRINTED_EXAMPLES, int(cfg.examples)))
    for window, *_, gt, pred, ok, _right in examples:
        print(f"  window {window}: {ok}  truth: {gt}\n{'':>{len(str(window)) + 13}}plan:  {pred}")
    return examples


def log_evaluation(cfg, run_dir: Path, checkpoint: Path, described: dict, system, data, outcome, planning, walk,
                   predictions: Path) -> Path:
    """Metrics, example plans, the accuracy-by-step plot (also ``accuracy_by_step.png``), the most-missed actions
    and the predictions file to the configured logger, in the training run's group, with the checkpoint as
    the run's input (W&B artifact lineage). Returns the plot."""
    from ddn_rl.evaluation.plots import plot_accuracy_by_step
    from ddn_rl.training.dashboard import log_most_missed, log_plans
    from ddn_rl.training.logging import close_logger, log_artifact, log_scalars, make_logger, recorded_run_group, use_artifact

    plot_path = run_dir / "accuracy_by_step.png"
    config = {**OmegaConf.to_container(cfg, resolve=True), "checkpoint_used": described}
    logger = make_logger(cfg.logger, run_dir, f"eval_{system.system_name}_T{data.horizon}", config=config,
                         group=recorded_run_group(checkpoint.parent.parent))
    try:
        use_artifact(logger, checkpoint, f"{system.system_name}-checkpoint", metadata=described)
        log_scalars(logger, {f"{cfg.split}/{k}": v for k, v in planning["metrics"].items()})
        if walk is not None:
            log_scalars(logger, {f"{cfg.split}/walkthrough/{k}": v for k, v in walk["metrics"].items()})
        plans = plans_of(outcome)
        log_plans(logger, cfg.split, plans, data, examples=int(cfg.examples), plot_path=plot_path)
        log_most_missed(logger, cfg.split, plans, data, note=f"{cfg.split} plans of {checkpoint}: {len(outcome.gt)} windows")
        log_artifact(logger, predictions, name=f"predictions_{system.system_name}_T{data.horizon}", kind="predictions")
    finally:
        close_logger(logger)
    if not plot_path.is_file():  # no logger: the plot is still written
        plot_accuracy_by_step(planning["accuracy_by_step"], plot_path, title=f"{cfg.split}: accuracy by step")
    return plot_path


def run(cfg: DictConfig) -> Path:
    from ddn_rl.data.curation import describe_protocol
    from ddn_rl.evaluation.evaluate import collect_plans, evaluate_planning, evaluate_uncertainty, evaluate_walkthrough
    from ddn_rl.evaluation.report import describe_evaluation, write_predictions, write_results
    from ddn_rl.training.rundir import check_owner
    from ddn_rl.utils.recipe import make_device

    check_options(cfg)
    device = make_device(cfg.device)
    run_dir = Path(os.getcwd())
    check_owner(run_dir, None, None, resumable=False)  # another run's results.json or checkpoints are never overwritten
    checkpoint, system, data, described = load_for_evaluation(cfg, device)

    t0 = time.perf_counter()
    shown = ProgressWindows(data, f"planning {cfg.split}", enabled=bool(cfg.get("progress", True)))
    try:
        outcome = collect_plans(system, shown, batch_size=int(cfg.batch_size), device=device)
    finally:
        shown.close()
    plan_s = time.perf_counter() - t0
    interval = cfg.get("interval", "videos")
    miou_batch = cfg.get("miou_batch_size", 32)
    planning = evaluate_planning(outcome, confidence=float(cfg.confidence), n_resamples=int(cfg.bootstrap_resamples), seed=int(cfg.seed),
                                 interval=interval, miou_batch_size=None if miou_batch is None else int(miou_batch))
    walk = None
    if cfg.walkthrough and getattr(system, "supports_walkthrough", False):
        shown = ProgressWindows(data, f"ordering {cfg.split} clips", enabled=bool(cfg.get("progress", True)))
        try:
            walk = evaluate_walkthrough(system, shown, batch_size=int(cfg.batch_size), seed=int(cfg.seed), confidence=float(cfg.confidence),
                                        n_resamples=int(cfg.bootstrap_resamples), device=device, interval=interval)
        finally:
            shown.close()
    uncertainty = evaluate_uncertainty(outcome, data.num_actions, weights=cfg.get("plan_weights", "auto"),
                                       confidence=float(cfg.confidence), n_resamples=int(cfg.bootstrap_resamples),
                                       seed=int(cfg.seed), interval=interval)
    description = describe_evaluation(describe_protocol(data.curation_config), planning["interval"], planning["metric_variants"])
    print_report(cfg, system, data, outcome, planning, walk, uncertainty, description, plan_s, device)

    predictions = write_predictions(run_dir / "predictions.jsonl", outcome.window, outcome.gt, outcome.pred, data.action_names,
                                    window_info=window_info(data, outcome))
    log_evaluation(cfg, run_dir, checkpoint, described, system, data, outcome, planning, walk, predictions)
    config = OmegaConf.to_container(cfg, resolve=True)
    config["data"] = {**data.curation_config.to_dict(), "cache_root": cfg.data.get("cache_root")}  # the data actually used
    results = {
        "checkpoint": str(checkpoint),
        "checkpoint_used": described,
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
