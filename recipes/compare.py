"""Compare every system of the paper on the same data and seeds: Table 1 (planning) and Table 2 (walkthrough).

For each horizon in ``horizons`` and each seed in ``seeds``, every system in ``planning_systems`` ∪
``walkthrough_systems`` is built from ``ddn_rl/conf/model/<name>.yaml`` (+ ``model_overrides.<name>``),
fitted and trained by :func:`ddn_rl.training.train_system` on the training split (model selection on
the validation split: by success rate for systems that plan, by walkthrough pairwise accuracy for the
walkthrough-only ones), and scored on the test split:

- Table 1: every test window planned with ``system.plan`` (:func:`ddn_rl.evaluation.evaluate.collect_plans`),
  SR / mAcc / mIoU (:mod:`ddn_rl.metrics.planning`);
- Table 2: the middle clips of every test window shuffled (the same shuffles for every system) and put
  back in order with ``system.order`` (:func:`ddn_rl.evaluation.evaluate.evaluate_walkthrough`),
  Hamming distance and pairwise accuracy.

Each cell is the mean over seeds with a 90 % interval that covers both the training-seed spread and the
test-sampling error (:func:`ddn_rl.metrics.bootstrap.seed_video_interval`: a t-interval with the seeds'
variance plus the bootstrap variance over test videos; a deterministic system such as retrieval gets the
width of its test-sampling error, not zero). The run directory gets ``tables.md`` (both tables, headed by
the protocol, the interval method and the metric variants), ``results.json`` (every number: per seed,
with bootstrap intervals over test videos, and aggregated; the same self-description) and a W&B run
(offline by default) with the tables and the aggregated numbers.

The jobs (one per horizon, seed and system) run in ``workers`` processes at ``num_threads`` each
(default 2; 1 = one after another in this process): each is seeded on its own and the results are
gathered in the sequential order, so the tables do not depend on ``workers``; the data of every horizon
is curated (and checked) here first and the workers read it from the cache. A system whose results
do not depend on the seed (``seed_invariant``: retrieval) runs once per horizon; its record is used for
every seed (``same_as_seed`` in ``results.json``), which is what running it again would give.

Usage::

    python recipes/compare.py                    # the full comparison (3 seeds, T = 3 and 4)
    python recipes/compare.py compare=quick      # a few minutes: a data subset, few epochs
    python recipes/compare.py compare=smoke      # seconds: the end-to-end test's settings
    python recipes/compare.py data=coin data.annotations_root=/data/coin compare=quick   # COIN (or data=niv ...)
    python recipes/compare.py seeds=[0] horizons=[3] planning_systems=[random,retrieval] walkthrough_systems=[]
"""

from __future__ import annotations

import copy
import json
import logging
import math
import os
import platform
import shlex
import shutil
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Mapping

# OpenMP threads that spin while waiting collapse throughput on a shared CPU; PASSIVE as in recipes/train.py.
# Set before torch is imported; an explicit OMP_WAIT_POLICY wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated", category=DeprecationWarning)

log = logging.getLogger("compare")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "compare.yaml"

PLANNING_METRICS = ("success_rate", "mean_accuracy", "miou")
UNCERTAINTY_METRICS = ("mode_precision", "mode_recall", "kl", "nll", "kl/pdpp", "nll/pdpp")
WALKTHROUGH_METRICS = ("hamming_distance", "pairwise_accuracy")
#: systems whose plans are random draws from a ``model.seed`` stream (the comparison sets it to the run's seed)
SEEDED_SAMPLERS = ("random", "diffusion")
#: display names of the systems (the paper's row labels)
SYSTEM_LABELS = {
    "random": "Random",
    "retrieval": "Retrieval-Based",
    "wltdo": "WLTDO",
    "uaaa": "UAAA",
    "upn": "UPN",
    "diffusion": "Diffusion (PDPP-style)",
    "ddn_no_p": "DDN w/o P",
    "ddn_no_t": "DDN w/o T",
    "ddn": "DDN",
    "ddn_paper": "DDN (paper's score)",
    "visual_ordering": "Visual Ordering",
    "causal_infogan": "Causal InfoGAN",
}


def as_dict(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def model_config(cfg: DictConfig, name: str, seed: int, snapshot: Mapping | None = None) -> dict:
    """``ddn_rl/conf/model/<name>.yaml`` without ``name``, updated with ``model_overrides.<name>``.

    ``snapshot`` (from :func:`model_configs`) holds the files as read at the start of a comparison, so
    a file edited while a long comparison runs cannot change the later runs.
    """
    if snapshot is not None and name in snapshot:
        merged = dict(snapshot[name])
        if name in SEEDED_SAMPLERS:
            merged["seed"] = int(seed)
        return merged
    from ddn_rl.pipeline import model_config as read_model_config
    from ddn_rl.utils.config import config_mapping

    merged = read_model_config(name, config_mapping(cfg, "model_overrides", "{system: {key: value}}").get(name) or {})
    if name in SEEDED_SAMPLERS:
        merged["seed"] = int(seed)  # a different random stream per seed
    return merged


def model_configs(cfg: DictConfig, names) -> dict:
    """Every listed system's model config, read once (see :func:`model_config`)."""
    return {name: model_config(cfg, name, 0) for name in names}


def optim_config(cfg: DictConfig, name: str) -> dict:
    """The shared ``optim`` updated with ``optim_overrides.<name>``."""
    from ddn_rl.utils.config import config_mapping

    overrides = config_mapping(cfg, "optim_overrides", "{system: {key: value}}").get(name) or {}
    return OmegaConf.to_container(OmegaConf.merge(cfg.optim, overrides), resolve=True)


#: what this process has loaded: the annotations, parsed once ({(dataset, annotations_root, split_root):
#: release}), and the splits of one horizon per storage variant (the horizon its jobs are at)
_RELEASES: dict = {}
_SPLITS: dict = {"horizon": None, "variants": {}}


def parsed_release(node):
    """The annotations ``node`` (a ``data`` config) names, parsed on the first call of this process."""
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.data.releases import load_release
    from ddn_rl.utils.config import build_config

    curation = build_config(CurationConfig, node, "data", ignore=NON_CURATION_KEYS)
    key = (curation.dataset, curation.annotations_root, curation.split_root)
    if key not in _RELEASES:
        _RELEASES[key] = load_release(curation)
    return _RELEASES[key]


def make_datasets(cfg: DictConfig, horizon: int, data_overrides: Mapping | None = None) -> dict:
    """The train / val / test splits of one horizon (curated into the cache on first use).

    ``data_overrides`` change storage options only (e.g. ``keep_frames``); :func:`check_same_windows`
    verifies that they leave the windows as they are.
    """
    from ddn_rl.pipeline import make_splits

    node = OmegaConf.merge(cfg.data, data_overrides or {})
    root = node.get("cache_root", None)
    root = hydra.utils.to_absolute_path(root) if root else None
    return make_splits(node, horizon, int(cfg.batch_size), cache_root=root, progress=bool(cfg.progress),
                       release=parsed_release(node))


def system_data(cfg: DictConfig, horizon: int, name: str | None = None) -> dict:
    """The splits ``name`` trains on (its ``data_overrides`` storage variant, if any), loaded once per
    process and horizon; ``name=None``: the plain splits."""
    override = as_dict(cfg.data_overrides.get(name, None)) if name is not None else None
    key = json.dumps(override or {}, sort_keys=True)
    if _SPLITS["horizon"] is None:
        from ddn_rl.utils.jobs import at_process_exit

        at_process_exit(release_splits)
    if _SPLITS["horizon"] != horizon:  # one horizon at a time: the jobs come in horizon order
        _SPLITS.update(horizon=horizon, variants={})
    if key not in _SPLITS["variants"]:
        _SPLITS["variants"][key] = make_datasets(cfg, horizon, override or None)
    return _SPLITS["variants"][key]


def check_same_windows(reference: Mapping, other: Mapping, what: str) -> None:
    """Raise unless ``other`` has exactly the windows of ``reference`` (counts, actions, observations)."""
    import torch

    for split, ds in reference.items():
        alt = other[split]
        if ds.num_windows != alt.num_windows:
            raise ValueError(f"{what}: the {split} split has {alt.num_windows} windows instead of {ds.num_windows}")
        a, b = next(iter(ds.iter_windows(64))), next(iter(alt.iter_windows(64)))
        for key in ("action", "observation", "goal_observation"):
            if not torch.equal(a[key], b[key]):
                raise ValueError(f"{what}: the {split} windows differ in {key!r}; data_overrides may only change storage options")


def run_one(
    cfg: DictConfig, name: str, horizon: int, seed: int, data: Mapping, run_dir: Path, tables: set[str], snapshot: Mapping | None = None
) -> dict:
    """Train ``name`` once and score it for the requested tables; returns the per-run record."""
    from ddn_rl.evaluation.evaluate import collect_plans, evaluate_planning, evaluate_uncertainty, evaluate_walkthrough
    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system
    from ddn_rl.training.checkpoint import load_checkpoint
    from ddn_rl.training.seeding import seed_everything
    from ddn_rl.utils.recipe import make_device

    train, val, test = data["train"], data["val"], data["test"]
    device = make_device(cfg.device)
    seed_everything(int(seed))  # the initial weights depend on the job's seed only, not on the jobs run before it
    system = build_system(name, train.obs_dim, train.num_actions, horizon, model_config(cfg, name, seed, snapshot)).to(device)
    check_tables(system, name, tables)
    plans = "planning" in tables
    out_dir = run_dir / "runs" / f"T{horizon}" / f"seed{seed}" / name
    optim = optim_config(cfg, name)
    t0 = time.perf_counter()
    reused = reusable_checkpoint(cfg, horizon, seed, name)
    if reused is not None:  # trained by an earlier comparison with the same model config: evaluate it again
        payload = load_checkpoint(reused, map_location=device)
        if payload["system"]["config"] != system.config:
            raise ValueError(f"reuse_runs: {reused} was trained with another model config for {name!r}")
        system.load_state_dict(payload["model"])
        extra = payload.get("extra") or {}
        best = extra.get("best") or {}
        trained = {"best_epoch": best.get("epoch"), "epochs_run": len(extra.get("history", [])),
                   "val_metrics": best.get("metrics", extra.get("last_val", {})), "reused_checkpoint": str(reused)}
    else:
        # model selection on validation planning, or on validation ordering for walkthrough-only systems
        result = train_system(system, train, val, optim, out_dir, logger=None, seed=int(seed), progress=bool(cfg.progress))
        if system.trainable and result.best_checkpoint is not None and result.best_checkpoint.is_file():
            system.load_state_dict(load_checkpoint(result.best_checkpoint, map_location=device)["model"])
        trained = {"best_epoch": result.best_epoch, "epochs_run": len(result.history), "val_metrics": result.val_metrics}
    train_s = time.perf_counter() - t0
    if hasattr(system, "reset"):
        system.reset()  # seeded systems start their stream again for the test split
    record: dict[str, Any] = {"system": name, "horizon": horizon, "seed": seed, "train_s": train_s, **trained}
    t1 = time.perf_counter()
    eval_kwargs = dict(confidence=float(cfg.confidence), n_resamples=int(cfg.n_resamples), seed=int(cfg.eval_seed),
                       keep_per_window=True)  # per-window values for the interval over seeds and videos (popped later)
    if plans:
        outcome = collect_plans(system, test, batch_size=int(cfg.eval_batch_size), device=device)  # with the start's frames when kept
        record["planning"] = evaluate_planning(outcome, **eval_kwargs)
        uncertainty = evaluate_uncertainty(outcome, test.num_actions, confidence=float(cfg.confidence),  # systems that return
                                           n_resamples=int(cfg.n_resamples), seed=int(cfg.eval_seed),  # their K best plans
                                           keep_resamples=True)  # resampled values for the interval over seeds (popped later)
        if uncertainty is not None:
            record["uncertainty"] = uncertainty
    if "walkthrough" in tables:
        record["walkthrough"] = evaluate_walkthrough(system, test, batch_size=int(cfg.eval_batch_size), device=device, **eval_kwargs)
    record["eval_s"] = time.perf_counter() - t1
    if not cfg.keep_checkpoints:
        shutil.rmtree(out_dir / "checkpoints", ignore_errors=True)
    return record


def release_splits() -> None:
    """Drop the splits :func:`system_data` keeps (at a worker's exit: their buffers' semaphores are freed)."""
    import gc

    _SPLITS.update(horizon=None, variants={})
    gc.collect()


def check_tables(system, name: str, tables) -> None:
    """Refuse a system listed for a table it cannot fill."""
    if "planning" in tables and not getattr(system, "supports_planning", True):
        raise ValueError(f"planning_systems: {name!r} does not plan action sequences (walkthrough only)")
    if "walkthrough" in tables and not system.supports_walkthrough:
        raise ValueError(f"walkthrough_systems: {name!r} does not order walkthrough clips")


def run_job(cfg: DictConfig, name: str, horizon: int, seed: int, run_dir: str, tables: list[str], snapshot: Mapping) -> dict:
    """One ``(T, seed, system)`` job of :func:`run_comparison`, here or in a worker process (``workers``):
    the splits from the cache (:func:`system_data`), then :func:`run_one` at ``num_threads``."""
    import torch

    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    return run_one(cfg, name, horizon, seed, system_data(cfg, horizon, name), Path(run_dir), set(tables), snapshot)


def warm_worker() -> None:
    """What a worker imports before its first job, while this process loads and checks the data."""
    import torch  # noqa: F401

    import ddn_rl.baselines  # noqa: F401  (every system's module)
    import ddn_rl.data.dataset  # noqa: F401  (torchrl's replay buffers)
    import ddn_rl.evaluation.evaluate  # noqa: F401
    import ddn_rl.training  # noqa: F401


def job_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` resolved, with its paths made absolute: what a worker process needs (no hydra there)."""
    plain = OmegaConf.to_container(cfg, resolve=True)
    root = plain["data"].get("cache_root")
    plain["data"]["cache_root"] = hydra.utils.to_absolute_path(root) if root else None
    plain["reuse_runs"] = [hydra.utils.to_absolute_path(str(r)) for r in plain.get("reuse_runs") or []]
    return OmegaConf.create(plain)


def worker_count(cfg: DictConfig, jobs: int) -> int:
    """``workers`` (null: the CPUs this process may use over ``num_threads``), at most one per job."""
    from ddn_rl.utils.jobs import available_cpus

    value = cfg.get("workers", 1)
    if value is None:
        value = max(1, available_cpus() // max(1, int(cfg.num_threads or 1)))
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"workers: must be an integer >= 1 or null (one per CPU), got {value!r}")
    return max(1, min(value, jobs))


def reusable_checkpoint(cfg: DictConfig, horizon: int, seed: int, name: str) -> Path | None:
    """The best checkpoint of ``(horizon, seed, name)`` in one of ``cfg.reuse_runs`` (earlier run dirs), if any."""
    from ddn_rl.pipeline import reusable_checkpoint as find

    return find([hydra.utils.to_absolute_path(str(root)) for root in cfg.get("reuse_runs", None) or []], horizon, seed, name)


def split_per_window(record: dict, store: dict) -> None:
    """Move the per-window values of ``record`` into ``store[(table, T, system)]`` (a list over seeds)
    and the windows' video ids into ``store[(table, T)]``; results files keep only the aggregates."""
    for table, key in (("planning", "per_window"), ("walkthrough", "per_window"), ("uncertainty", "resamples")):
        if table in record and key in record[table]:
            store.setdefault((table, record["horizon"], record["system"]), []).append(record[table].pop(key))
            store[(table, record["horizon"])] = record[table].pop("video")


def aggregate(records: list[dict], table: str, metrics: tuple[str, ...], confidence: float,
              per_window: Mapping | None = None, n_resamples: int = 1000, seed: int = 0) -> dict:
    """``{T: {system: {metric: (mean, low, high)}}}`` over seeds, for one table.

    With the per-window values of every seed (``per_window``, from :func:`split_per_window`) the interval
    is :func:`~ddn_rl.metrics.bootstrap.seed_video_interval` (seeds + test videos); for the uncertainty
    table, whose metrics are recomputed on each resample, ``per_window`` holds each seed's resampled
    values (the same resamples for every seed) and the interval is
    :func:`~ddn_rl.metrics.bootstrap.seed_resample_interval`. Without them: the Student-t interval over
    seeds alone (:func:`~ddn_rl.metrics.aggregate_over_seeds`).
    """
    import numpy as np

    from ddn_rl.metrics import aggregate_over_seeds
    from ddn_rl.metrics.bootstrap import group_index, seed_resample_interval, seed_video_interval

    grouped: dict[int, dict[str, list[dict]]] = {}
    for r in records:
        if table in r:
            grouped.setdefault(r["horizon"], {}).setdefault(r["system"], []).append({m: r[table]["metrics"][m] for m in metrics})

    def over_seeds(h: int, name: str, per_seed: list[dict]) -> dict:
        values = (per_window or {}).get((table, h, name))
        if not values or len(values) != len(per_seed):
            return aggregate_over_seeds(per_seed, confidence=confidence)
        groups = per_window.get((table, h))
        if table == "uncertainty":  # resampled values of recomputed metrics
            n_units = group_index(groups, len(groups))[1] if groups is not None else None
            n_units = n_units or next(r[table]["num_windows"] for r in records if table in r and r["horizon"] == h)
            return {m: seed_resample_interval([s[m] for s in per_seed], np.stack([v[m] for v in values]), n_units,
                                              confidence=confidence) for m in metrics}
        return {m: seed_video_interval(np.stack([v[m] for v in values]), groups, confidence=confidence,
                                       n_resamples=n_resamples, seed=seed) for m in metrics}

    def clipped(cells: dict) -> dict:  # a t-interval can leave the metric's range: clip it for display
        out = {}
        for m, (mean, low, high) in cells.items():
            top = math.inf if m == "hamming_distance" or m.startswith(("kl", "nll")) else 1.0
            out[m] = (mean, low if math.isnan(low) else min(max(low, 0.0), top), high if math.isnan(high) else min(max(high, 0.0), top))
        return out

    return {
        h: {name: clipped(over_seeds(h, name, per_seed)) for name, per_seed in systems.items()}
        for h, systems in grouped.items()
    }


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def render_table(agg: dict, systems: list[str], metrics: tuple[str, ...], fmt: Mapping | None = None) -> str:
    """One Markdown table: a row per system, ``T=<h> <metric>`` columns for each horizon."""
    from ddn_rl.evaluation.report import DEFAULT_LABELS, metrics_table

    horizons = sorted(agg)
    rows, labels, fmts = {}, {}, {}
    for name in systems:
        cells = {}
        for h in horizons:
            for m in metrics:
                key = f"T{h}/{m}"
                labels[key] = f"T={h} {DEFAULT_LABELS.get(m, m)}"
                if fmt and m in fmt:
                    fmts[key] = fmt[m]
                if name in agg[h]:
                    cells[key] = agg[h][name][m]
        rows[SYSTEM_LABELS.get(name, name)] = cells
    columns = [f"T{h}/{m}" for h in horizons for m in metrics]
    return metrics_table(rows, metrics=columns, fmt=fmts or None, labels=labels)


def describe_data(data: Mapping) -> dict:
    train = data["train"]
    return {
        "dataset": getattr(train, "dataset", "crosstask"),
        "feature_source": train.feature_source,
        "obs_dim": train.obs_dim,
        "num_actions": train.num_actions,
        "windows": {split: int(ds.num_windows) for split, ds in data.items()},
        "cache_path": str(train.cache_path),
    }


def describe_comparison(cfg: DictConfig, records: list[dict], confidence: float) -> dict:
    """The protocol, the tables' interval method and the metric variants (tables.md and results.json)."""
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig, describe_protocol
    from ddn_rl.utils.config import build_config
    from ddn_rl.evaluation.report import describe_evaluation
    from ddn_rl.metrics.bootstrap import INTERVAL_METHODS

    per_run = next((r["planning"] for r in records if "planning" in r), None) or next(
        (r["walkthrough"] for r in records if "walkthrough" in r), {})
    by_video = (per_run.get("interval") or {}).get("method", "videos") == "videos"
    interval = {
        "method": "seeds+videos" if by_video else "seeds+windows",
        "description": INTERVAL_METHODS["seeds+videos"] if by_video else
        INTERVAL_METHODS["seeds+videos"].replace("over videos", "over windows (no video ids)"),
        "confidence": confidence,
        "n_resamples": int(cfg.n_resamples),
        "num_videos": (per_run.get("interval") or {}).get("num_videos"),
        "num_windows": (per_run.get("interval") or {}).get("num_windows"),
        "per_run": per_run.get("interval"),
    }
    return describe_evaluation(describe_protocol(build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)), interval, per_run.get("metric_variants"))


#: the tables' names on the dashboard and their bar plots (``<name>.png`` in the run directory), and the
#: metrics shown in % (the others: Hamming distance in clips, KL and NLL in nats)
TABLE_NAMES = ("table1_planning", "table2_walkthrough", "table3_uncertainty")
PERCENT_METRICS = ("success_rate", "mean_accuracy", "miou", "pairwise_accuracy", "mode_precision", "mode_recall")


def log_tables(logger, run_dir: Path, *tables, title: str) -> None:
    """Tables 1-3 (``(agg {T: {system: cells}}, systems, metrics)`` each) as dashboard tables and bar plots,
    the plots also as ``table<n>_*.png`` in the run directory."""
    from ddn_rl.training.dashboard import log_results_table

    for name, (agg, systems, metrics) in zip(TABLE_NAMES, tables):
        results = {SYSTEM_LABELS.get(s, s): {h: agg[h][s] for h in sorted(agg) if s in agg[h]} for s in systems}
        results = {label: cells for label, cells in results.items() if cells}
        if results:
            log_results_table(logger, name, results, metrics, percent=[m for m in metrics if m in PERCENT_METRICS],
                              title=f"{name.split('_', 1)[1]} ({title})", plot_path=run_dir / f"{name}.png")


def comparison_plan(cfg: DictConfig) -> tuple[list[str], list[str], list[str], list[int], list[int]]:
    """The planning and walkthrough rows, every system once, the horizons and the seeds (refused when empty), after
    the top-level keys and the sizes and confidence that are only used once every job has run (each refused naming its key)."""
    from ddn_rl.pipeline import check_system_names
    from ddn_rl.utils.recipe import check_recipe_config, check_run_options

    check_recipe_config(cfg, CONFIG_FILE)
    planning = check_system_names(cfg.planning_systems, "planning_systems")
    walkthrough = check_system_names(cfg.walkthrough_systems, "walkthrough_systems")
    systems = list(dict.fromkeys(planning + walkthrough))
    for key, least in (("horizons", 1), ("seeds", 0)):
        if any(isinstance(v, bool) or not isinstance(v, int) or v < least for v in cfg[key]):
            raise ValueError(f"{key}: expected a list of integers >= {least}, got {list(cfg[key])}")
    horizons, seeds = [int(h) for h in cfg.horizons], [int(s) for s in cfg.seeds]
    if not systems:
        raise ValueError("planning_systems and walkthrough_systems are both empty: nothing to compare")
    if not horizons or not seeds:
        raise ValueError("horizons and seeds must each list at least one value")
    check_run_options(cfg, {"batch_size": 1, "eval_batch_size": 1, "n_resamples": 1}, nullable=("num_threads",))
    worker_count(cfg, 1)  # a bad workers value fails now, not after the data are curated
    return planning, walkthrough, systems, horizons, seeds


def load_horizon(cfg: DictConfig, horizon: int, systems) -> tuple[dict, dict, dict]:
    """The splits of one horizon, each system's storage variant of the same windows (``data_overrides``), and
    what was loaded."""
    t0 = time.perf_counter()
    data = system_data(cfg, horizon)
    variants = {}  # per-system storage variants of the same windows (e.g. UAAA's frames)
    for name in systems:
        override = as_dict(cfg.data_overrides.get(name, None))
        if override:
            variants[name] = system_data(cfg, horizon, name)
            check_same_windows(data, variants[name], f"data_overrides.{name}")
    info = {**describe_data(data), "load_s": time.perf_counter() - t0,
            "variants": {n: str(v["train"].cache_path) for n, v in variants.items()}}
    log.info("T=%d: %s", horizon, info)
    return data, variants, info


def print_run(rec: Mapping, horizon: int, seed: int, name: str) -> None:
    print(
        f"[T={horizon} seed={seed}] {name:16s} train {rec['train_s']:6.1f}s eval {rec['eval_s']:5.1f}s  "
        + "  ".join(f"{k}={rec[t]['metrics'][k]:.4f}" for t, ks in (("planning", PLANNING_METRICS), ("walkthrough", WALKTHROUGH_METRICS))
                    if t in rec for k in ks),
        flush=True,
    )


def make_tables(cfg: DictConfig, records: list[dict], per_window: dict, planning, walkthrough) -> tuple[dict, dict]:
    """Tables 1-3 (aggregated cells) and their markdown."""
    from ddn_rl.evaluation.report import plain

    confidence = float(cfg.confidence)
    agg_kwargs = dict(per_window=per_window, n_resamples=int(cfg.n_resamples), seed=int(cfg.eval_seed))
    table1 = aggregate(records, "planning", PLANNING_METRICS, confidence, **agg_kwargs)
    table2 = aggregate(records, "walkthrough", WALKTHROUGH_METRICS, confidence, **agg_kwargs)
    md1 = render_table(table1, planning, PLANNING_METRICS) if table1 else ""
    md2 = render_table(table2, walkthrough, WALKTHROUGH_METRICS, fmt={"hamming_distance": plain}) if table2 else ""
    table3 = aggregate(records, "uncertainty", UNCERTAINTY_METRICS, confidence, **agg_kwargs)
    md3 = render_table(table3, [n for n in planning if any(n in t for t in table3.values())], UNCERTAINTY_METRICS,
                       fmt={m: plain for m in UNCERTAINTY_METRICS if m.startswith(("kl", "nll"))}) if table3 else ""
    return {"planning": table1, "walkthrough": table2, "uncertainty": table3}, {"planning": md1, "walkthrough": md2, "uncertainty": md3}


def tables_markdown(md: Mapping[str, str], records: list[dict], dataset: str, sources: list[str], seeds, description: Mapping,
                    confidence: float, elapsed: float) -> str:
    """``tables.md``: the command, data, features, seeds, intervals and time, then the three tables."""
    from ddn_rl.evaluation.report import evaluation_note
    from ddn_rl.metrics.bootstrap import INTERVAL_METHODS

    k_plans = sorted({r["uncertainty"]["k"] for r in records if "uncertainty" in r})
    header = (
        f"Command: `{shlex.join(['python', *sys.argv])}`. "
        f"Data: {dataset}. Features: {', '.join(sources)} "
        f"({f'stand-in renderer, NOT the real {dataset} features' if any(s.startswith('standin') for s in sources) else 'real'}). "
        f"Seeds {seeds}; cells: mean over seeds [{int(round(100 * confidence))}% interval over training seeds and test videos: "
        f"{description['interval']['description']}; clipped to the metric's range]; "
        f"SR, mAcc, mIoU, pairwise accuracy in %, Hamming distance in clips. Total time {elapsed / 60:.1f} min.\n\n"
        + evaluation_note(description)
    )
    md1, md2, md3 = md["planning"], md["walkthrough"], md["uncertainty"]
    return "\n\n".join(
        part
        for part in (
            "# Comparison",
            header,
            "## Table 1: procedure planning (test split)" if md1 else "",
            md1,
            "## Table 2: walkthrough planning (test split)" if md2 else "",
            md2,
            "## Table 3: probabilistic plans (test split)" if md3 else "",
            (f"K = {', '.join(map(str, k_plans))} plans per window: a planner's K best, weighted by the softmax of their "
             "scores (the diffusion planner's K samples have equal scores: each weighs 1/K); retrieval's K nearest "
             "training windows and random's K uniform plans, 1/K each; reference = the ground truth of the windows "
             "with the same first and last action (the releases' grouping); ModePrec, ModeRec in %, KL and NLL in "
             "nats over whole plans, (release) = the PDPP/SCHEMA formula (docs/metrics.md). Cells: mean over seeds ["
             + f"{int(round(100 * confidence))}% interval: "
             + INTERVAL_METHODS["seeds+videos/recomputed"] + "; every metric recomputed on each resample of test "
             "videos, the references included]. Systems that return a single plan are not listed.") if md3 else "",
            md3,
        )
        if part
    ) + "\n"


def log_summary(logger, run_dir: Path, tables: Mapping, md: Mapping[str, str], planning, walkthrough, title: str,
                step: int) -> None:
    """The tables' markdown as texts, the tables and their bar plots (:func:`log_tables`), and every
    aggregated cell (with its interval) as a ``final/...`` scalar."""
    from ddn_rl.training.logging import log_scalars, log_text

    log_text(logger, "table1_planning", md["planning"])
    log_text(logger, "table2_walkthrough", md["walkthrough"])
    if md["uncertainty"]:
        log_text(logger, "table3_uncertainty", md["uncertainty"])
    log_tables(logger, run_dir, (tables["planning"], planning, PLANNING_METRICS),
               (tables["walkthrough"], walkthrough, WALKTHROUGH_METRICS),
               (tables["uncertainty"], planning, UNCERTAINTY_METRICS), title=title)
    final = {}
    for table in ("planning", "walkthrough", "uncertainty"):
        for h, by_system in tables[table].items():
            for name, cells in by_system.items():
                for m, (mean, low, high) in cells.items():
                    final[f"final/T{h}/{table}/{name}/{m}"] = mean
                    if math.isfinite(low):
                        final[f"final/T{h}/{table}/{name}/{m}_low"] = low
                        final[f"final/T{h}/{table}/{name}/{m}_high"] = high
    log_scalars(logger, final, step=step)


def run_comparison(cfg: DictConfig, run_dir: Path) -> dict:
    """Everything :func:`main` does, callable from tests and notebooks; returns the results dict."""
    import torch

    from ddn_rl.data.curation import DATASET_LABELS, NON_CURATION_KEYS, CurationConfig
    from ddn_rl.evaluation.report import write_results
    from ddn_rl.training.logging import close_logger, log_scalars, make_logger
    from ddn_rl.utils.config import build_config
    from ddn_rl.utils.io import atomic_write_text
    from ddn_rl.utils.jobs import run_jobs, start_pool
    from ddn_rl.utils.recipe import make_device

    from ddn_rl.training.rundir import check_owner

    run_dir = Path(run_dir)
    planning, walkthrough, systems, horizons, seeds = comparison_plan(cfg)
    check_owner(run_dir, None, None, resumable=False)  # another run's results.json is never overwritten
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    make_device(cfg.device)  # fails early on a bad device
    snapshot = model_configs(cfg, systems)  # fails early on a missing config
    logger = make_logger(cfg.logger, run_dir, "compare", config={**as_dict(cfg), "model_configs": snapshot})
    records: list[dict] = []
    per_window: dict = {}
    data_info: dict[int, dict] = {}
    t_start = time.perf_counter()
    # the workers start now and import what the jobs need while the data are loaded and checked here
    pool = start_pool(worker_count(cfg, len(horizons) * len(seeds) * len(systems)), warm_up=warm_worker)
    try:
        from ddn_rl.systems import build_system

        for horizon in horizons:  # curated (once, here) and checked before any job starts
            data_info[horizon] = load_horizon(cfg, horizon, systems)[2]
        info = data_info[horizons[0]]
        invariant = set()  # systems whose results do not depend on the seed: one job per horizon serves every seed
        for name in systems:  # every system can fill its tables (refused now, not after the jobs before it)
            system = build_system(name, info["obs_dim"], info["num_actions"], horizons[0], model_config(cfg, name, 0, snapshot))
            check_tables(system, name, {t for t, names in (("planning", planning), ("walkthrough", walkthrough)) if name in names})
            if getattr(system, "seed_invariant", False) and name not in SEEDED_SAMPLERS:
                invariant.add(name)
        # every (T, seed, system) job, on the same windows; gathered in this order whatever ran them
        jobs = [(horizon, seed, name) for horizon in horizons for seed in seeds for name in systems]
        ran = [job for job in jobs if job[2] not in invariant or job[1] == seeds[0]]
        shared = job_config(cfg)
        args = [(shared, name, horizon, seed, str(run_dir),
                 sorted(t for t, names in (("planning", planning), ("walkthrough", walkthrough)) if name in names), snapshot)
                for horizon, seed, name in ran]
        workers = worker_count(cfg, len(ran))
        labels = [f"T={horizon} seed={seed} {name}" for horizon, seed, name in ran]
        results_in_order = run_jobs(run_job, args, workers=workers, labels=labels, pool=pool)
        pool = None  # run_jobs shuts it down
        first_seed: dict[tuple[int, str], dict] = {}
        for horizon, seed, name in jobs:
            if name in invariant and seed != seeds[0]:  # the first seed's job, which a seed does not change
                rec = {**copy.deepcopy(first_seed[horizon, name]), "seed": seed, "same_as_seed": seeds[0], "train_s": 0.0, "eval_s": 0.0}
            else:
                rec = next(results_in_order)
                if name in invariant:
                    first_seed[horizon, name] = copy.deepcopy(rec)
            split_per_window(rec, per_window)
            records.append(rec)
            summary = {f"T{horizon}/{t}/{name}/{k}": v for t in ("planning", "walkthrough") if t in rec for k, v in rec[t]["metrics"].items()}
            log_scalars(logger, summary, step=len(records))
            print_run(rec, horizon, seed, name)
        results_in_order.close()
        confidence = float(cfg.confidence)
        tables, md = make_tables(cfg, records, per_window, planning, walkthrough)
        elapsed = time.perf_counter() - t_start
        sources = sorted({d["feature_source"] for d in data_info.values()})
        dataset = DATASET_LABELS[build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS).dataset]
        description = describe_comparison(cfg, records, confidence)
        text = tables_markdown(md, records, dataset, sources, seeds, description, confidence, elapsed)
        atomic_write_text(run_dir / "tables.md", text)
        results = {
            "evaluation": description,
            "tables": tables,
            "markdown": md,
            "runs": records,
            "data": data_info,
            "command": shlex.join(["python", *sys.argv]),
            "config": as_dict(cfg),
            "model_configs": snapshot,
            "seeds": seeds,
            "horizons": horizons,
            "confidence": confidence,
            "elapsed_s": elapsed,
            "machine": {"platform": platform.platform(), "processor": cpu_model(), "torch_threads": torch.get_num_threads(), "workers": workers,
                        "cpu_count": os.cpu_count(), "torch": torch.__version__},
        }
        write_results(run_dir / "results.json", results)
        log_summary(logger, run_dir, tables, md, planning, walkthrough, ", ".join(sources) + " features", step=len(records) + 1)
    finally:
        if pool is not None:  # refused before any job ran
            pool.shutdown(wait=False, cancel_futures=True)
        close_logger(logger)
    print(text)
    print(f"wrote {run_dir / 'tables.md'} and {run_dir / 'results.json'}")
    return results


@hydra.main(config_path="../configs", config_name="compare", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(lambda c: run_comparison(c, Path(HydraConfig.get().runtime.output_dir)), cfg, log)


if __name__ == "__main__":
    main()
