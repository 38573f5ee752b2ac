"""Closed-loop, receding-horizon planning on held-out videos: every system replans after each real step.

For each horizon in ``horizons``, seed in ``seeds`` and system in ``systems``, the system is trained on the
training split (model selection on the validation split) or loaded from ``checkpoints``; then every test
window is planned twice:

- **open loop** (the paper's protocol): one plan of ``T`` steps from the start and the goal
  (:func:`ddn_rl.evaluation.evaluate.collect_plans`);
- **closed loop**: the window is replayed in a :class:`~ddn_rl.envs.replay.WindowReplayEnv`; at each step
  the system plans the steps left from the real observation after the true earlier steps
  (:class:`~ddn_rl.planners.replanning.ReplanningPolicy`), its first action is scored, and the true step
  happens whatever it said (:func:`ddn_rl.evaluation.closed_loop.collect_closed_loop`).

The table has, per system and horizon, the closed-loop step accuracy and whole-sequence success, the
open-loop success and the difference closed − open (paired over the same windows), each the mean over
seeds with a 90 % interval over training seeds and test videos (docs/closed_loop.md). The run directory
gets ``tables.md`` and ``results.json`` (last, atomically).

    python recipes/closed_loop.py                                   # DDN, w/o T, diffusion, retrieval, random; T = 3
    python recipes/closed_loop.py closed_loop=quick                 # a data subset and few epochs
    python recipes/closed_loop.py 'checkpoints={ddn: {3: outputs/train/ddn-T3/<run>/checkpoints/best.pt}}' seeds=[0]
    python recipes/closed_loop.py 'reuse_runs=[outputs/compare/<run>]'    # the comparison's kept checkpoints, every seed
"""

from __future__ import annotations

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
log = logging.getLogger("closed_loop")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "closed_loop.yaml"

#: the table's columns: closed-loop metrics, then the open-loop success and the gain
COLUMNS = ("step_accuracy", "success_rate", "open_loop_success_rate", "success_gain")
LABELS = {"step_accuracy": "closed step acc", "success_rate": "closed SR", "open_loop_success_rate": "open SR",
          "success_gain": "SR gain (closed − open)"}


def check_options(cfg: DictConfig) -> tuple[list[int], list[int], list[str], dict]:
    """Top-level keys, horizons, seeds, systems, sizes, confidence and checkpoints, with a clear error naming the
    key for each bad one (before any data are curated or any system trained)."""
    from ddn_rl.pipeline import check_system_names
    from ddn_rl.utils.recipe import check_recipe_config, check_run_options

    check_recipe_config(cfg, CONFIG_FILE)
    horizons, seeds, systems = list(cfg.horizons), list(cfg.seeds), list(cfg.systems)
    for key, values in (("horizons", horizons), ("seeds", seeds)):
        if not values or any(isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "horizons" else 0) for v in values):
            raise ValueError(f"{key}: expected a non-empty list of integers, got {values}")
    if not systems:
        raise ValueError("systems: empty; list at least one planning system")
    check_system_names(systems, "systems")
    check_run_options(cfg, {"batch_size": 1, "eval_batch_size": 1, "n_resamples": 1}, nullable=("num_threads",))
    from ddn_rl.planners.replanning import RECURRENT_STATE

    if cfg.recurrent_state not in RECURRENT_STATE:
        raise ValueError(f"recurrent_state: expected one of {RECURRENT_STATE}, got {cfg.recurrent_state!r}")
    checkpoints = OmegaConf.to_container(cfg.checkpoints, resolve=True) if cfg.checkpoints is not None else {}
    if not isinstance(checkpoints, dict) or any(not isinstance(v, dict) for v in checkpoints.values()):
        raise ValueError(f"checkpoints: expected {{system: {{T: path}}}}, got {checkpoints!r}")
    unknown = sorted(set(checkpoints) - set(systems))
    if unknown:
        raise ValueError(f"checkpoints: {unknown} are not in systems {systems}")
    if checkpoints and len(seeds) > 1:
        raise ValueError(f"checkpoints: a checkpoint is one trained seed; run with one seed (seeds=[0]), got seeds {seeds}")
    return horizons, seeds, systems, checkpoints


def checkpoint_for(cfg: DictConfig, checkpoints: dict, name: str, horizon: int, seed: int) -> tuple[str | None, bool]:
    """The checkpoint to load for ``(name, horizon, seed)``, if any, and whether it must match the model config:
    ``checkpoints`` first, then ``reuse_runs`` (earlier comparison or closed-loop runs with kept checkpoints)."""
    from ddn_rl.pipeline import reusable_checkpoint

    by_horizon = checkpoints.get(name) or {}
    path = by_horizon.get(horizon) or by_horizon.get(str(horizon))
    if path:
        return hydra.utils.to_absolute_path(str(path)), False
    reused = reusable_checkpoint([hydra.utils.to_absolute_path(str(r)) for r in cfg.get("reuse_runs", None) or []], horizon, seed, name)
    return (str(reused), True) if reused is not None else (None, False)


def model_config(cfg: DictConfig, name: str, seed: int) -> dict:
    """``ddn_rl/conf/model/<name>.yaml`` with ``model_overrides.<name>``; seeded samplers get the run's seed."""
    from compare import SEEDED_SAMPLERS  # recipes/compare.py, next to this script

    from ddn_rl.pipeline import model_config as read_model_config

    overrides = OmegaConf.to_container(cfg.model_overrides, resolve=True) or {}
    merged = read_model_config(name, overrides.get(name) or {})
    if name in SEEDED_SAMPLERS:
        merged["seed"] = int(seed)
    return merged


def evaluate_system(cfg: DictConfig, system, test, device) -> dict:
    """Open-loop plans and the closed-loop replay of every test window, scored together."""
    from ddn_rl.evaluation.closed_loop import collect_closed_loop, evaluate_closed_loop
    from ddn_rl.evaluation.evaluate import collect_plans

    t0 = time.perf_counter()
    open_loop = collect_plans(system, test, batch_size=int(cfg.eval_batch_size), device=device)
    if hasattr(system, "reset"):
        system.reset()  # seeded systems: the closed loop starts the stream again
    closed = collect_closed_loop(system, test, batch_size=int(cfg.eval_batch_size), device=device,
                                 recurrent_state=str(cfg.recurrent_state))
    result = evaluate_closed_loop(closed, open_loop, confidence=float(cfg.confidence), n_resamples=int(cfg.n_resamples),
                                  seed=int(cfg.eval_seed), keep_per_window=True)
    result["eval_s"] = time.perf_counter() - t0
    return result


def aggregate(records: list[dict], cfg: DictConfig) -> dict:
    """``{T: {system: {metric: (mean, low, high)}}}`` over seeds (interval over seeds and test videos)."""
    import numpy as np

    from ddn_rl.metrics.bootstrap import seed_video_interval

    grouped: dict = {}
    for r in records:
        grouped.setdefault(r["horizon"], {}).setdefault(r["system"], []).append(r["closed_loop"])
    out: dict = {}
    for h, by_system in grouped.items():
        out[h] = {}
        for name, runs in by_system.items():
            groups = runs[0]["video"]
            out[h][name] = {m: clipped(m, seed_video_interval(np.stack([run["per_window"][m] for run in runs]), groups,
                                                              confidence=float(cfg.confidence), n_resamples=int(cfg.n_resamples),
                                                              seed=int(cfg.eval_seed))) for m in runs[0]["per_window"]}
    return out


def clipped(metric: str, cell: tuple[float, float, float]) -> tuple[float, float, float]:
    """A t-interval can leave the metric's range: clip it ([-1, 1] for a gain, [0, 1] otherwise)."""
    import math

    mean, low, high = cell
    bottom = -1.0 if metric.endswith("_gain") else 0.0
    clip = lambda x: x if math.isnan(x) else min(max(x, bottom), 1.0)  # noqa: E731
    return mean, clip(low), clip(high)


def render_tables(agg: dict, systems: list[str]) -> str:
    from compare import SYSTEM_LABELS

    from ddn_rl.evaluation.report import metrics_table

    parts = []
    for h in sorted(agg):
        rows = {SYSTEM_LABELS.get(name, name): {m: agg[h][name][m] for m in COLUMNS} for name in systems if name in agg[h]}
        parts.append(f"## T = {h}\n\n" + metrics_table(rows, metrics=list(COLUMNS), labels=LABELS))
    return "\n\n".join(parts)


def run(cfg: DictConfig) -> Path:
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig, describe_protocol
    from ddn_rl.utils.config import build_config
    from ddn_rl.evaluation.report import describe_evaluation, evaluation_note, write_results
    from ddn_rl.pipeline import make_splits, train_or_load
    from ddn_rl.utils.io import atomic_write_text
    from ddn_rl.utils.recipe import make_device

    import torch

    from ddn_rl.training.rundir import check_owner

    horizons, seeds, systems, checkpoints = check_options(cfg)
    device = make_device(cfg.device)
    if cfg.num_threads:
        torch.set_num_threads(int(cfg.num_threads))
    run_dir = Path(os.getcwd())  # hydra.job.chdir: the run directory
    check_owner(run_dir, None, None, resumable=False)  # another run's results.json is never overwritten
    root = cfg.data.get("cache_root")
    root = hydra.utils.to_absolute_path(root) if root else None
    optim = OmegaConf.to_container(cfg.optim, resolve=True)
    configs = {name: model_config(cfg, name, 0) for name in systems}  # fails early on a missing or bad config
    records, feature_source, t_start = [], None, time.perf_counter()
    for horizon in horizons:
        splits = make_splits(cfg.data, horizon, int(cfg.batch_size), cache_root=root, progress=bool(cfg.progress))
        feature_source = splits["test"].feature_source
        for seed in seeds:
            for name in systems:
                checkpoint, expect_config = checkpoint_for(cfg, checkpoints, name, horizon, seed)
                system, record = train_or_load(
                    name, model_config(cfg, name, seed), optim, splits, horizon, run_dir / "runs" / f"T{horizon}" / f"seed{seed}" / name,
                    seed=seed, device=device, checkpoint=checkpoint, progress=bool(cfg.progress), expect_config=expect_config)
                if not getattr(system, "supports_planning", True):
                    raise ValueError(f"systems: {name!r} does not plan action sequences (walkthrough only)")
                record["closed_loop"] = evaluate_system(cfg, system, splits["test"], device)
                records.append(record)
                m = record["closed_loop"]["metrics"]
                print(f"[T={horizon} seed={seed}] {name:10s} closed: step acc {100 * m['step_accuracy']:.2f} SR {100 * m['success_rate']:.2f}"
                      f" | open: SR {100 * m['open_loop_success_rate']:.2f} mAcc {100 * m['open_loop_mean_accuracy']:.2f}", flush=True)
    agg = aggregate(records, cfg)
    for r in records:  # per-window values only served the intervals over seeds
        r["closed_loop"].pop("per_window")
        r["closed_loop"].pop("video")
    first = records[0]["closed_loop"]
    description = describe_evaluation(describe_protocol(build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)), first["interval"])
    source = f"{feature_source} ({'stand-in renderer, NOT the real CrossTask features' if feature_source.startswith('standin') else 'real'})"
    header = (f"# Closed-loop planning on held-out videos\n\nFeatures: {source}. Seeds {seeds}. Closed loop: at each step the system "
              "plans the steps left from the real observation after the true earlier steps; its first action is scored, then the "
              f"true step happens; P's recurrent state: {cfg.recurrent_state}. Open loop: one plan from start and goal. Cells: %, mean over seeds "
              f"[{int(round(100 * float(cfg.confidence)))} % interval over training seeds and test videos, clipped to the "
              "metric's range]; the gain is paired "
              f"over the same windows. Total time {(time.perf_counter() - t_start) / 60:.1f} min.\n\n" + evaluation_note(description))
    text = atomic_write_text(run_dir / "tables.md", header + "\n\n" + render_tables(agg, systems) + "\n")
    path = write_results(run_dir / "results.json", {"feature_source": feature_source, "evaluation": description, "tables": agg,
                                                    "runs": records, "model_configs": configs,
                                                    "config": OmegaConf.to_container(cfg, resolve=True)})
    print("\n" + text.read_text())
    print(f"results: {path}")
    return path


@hydra.main(config_path="../configs", config_name="closed_loop", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
