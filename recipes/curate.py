"""Curate procedure-planning windows (CrossTask, COIN, NIV) for one horizon; print the report and the cache location.

    python recipes/curate.py                              # PDPP split, T=3, 105 actions, stand-in features
    python recipes/curate.py horizon=6 data.split=plate   # any curation option (configs/data/default.yaml)
    python recipes/curate.py data=schema                  # a preset: SCHEMA's split, rounding and window
    python recipes/curate.py data=pdpp count_only=true    # window counts from the annotations alone (no features)
    python recipes/curate.py data=real data.features_root=/data/crosstask   # the real features
    python recipes/curate.py data=coin data.annotations_root=/data/coin     # COIN (the folder holding COIN.json)
    python recipes/curate.py data=niv data.annotations_root=/data/niv       # NIV (the folder holding csvs/)

All splits (train, val, test) are curated at once into one cache entry keyed by every option, the
horizon, the annotations and the feature source; a second run with the same options loads it.
"""

from __future__ import annotations

import logging
import time
import warnings
from pathlib import Path

import hydra
from omegaconf import DictConfig

from ddn_rl.utils.recipe_help import install as install_help  # noqa: E402

install_help()  # --help lists only this recipe's config groups (configs/hydra/help/recipe.yaml)

warnings.filterwarnings("ignore", message=".*inherits from WeightUpdaterBase is deprecated.*", category=DeprecationWarning)
log = logging.getLogger("curate")
CONFIG_FILE = Path(__file__).resolve().parents[1] / "configs" / "curate.yaml"


def make_dataset(cfg: DictConfig):
    """The train split of the curated windows (curating all splits first if the cache is cold)."""
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.utils.config import build_config
    from ddn_rl.data.dataset import CrossTaskPlanning

    config = build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)
    return CrossTaskPlanning("train", horizon=cfg.horizon, config=config, root=cfg.data.get("cache_root"),
                             progress=bool(cfg.get("progress", True)))


def run(cfg: DictConfig) -> None:
    from ddn_rl.data.curation import format_report
    from ddn_rl.utils.recipe import check_recipe_config

    check_recipe_config(cfg, CONFIG_FILE)  # a +typo= key, count_only=maybe
    t0 = time.perf_counter()
    if cfg.get("count_only", False):
        from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig, count_windows
        from ddn_rl.data.releases import load_release
        from ddn_rl.utils.config import build_config

        config = build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)
        counts = count_windows(load_release(config), config, int(cfg.horizon))
        print("windows (annotations only, every video counted as having features): "
              + ", ".join(f"{k}={v}" for k, v in counts.items()) + f" (T={cfg.horizon})")
        return
    dataset = make_dataset(cfg)
    report = dataset.report
    print(format_report(report))
    windows = {s: report["splits"][s]["total"]["windows"] for s in report["splits"]}
    splits = ", ".join(f"{s}={n}" for s, n in windows.items()) + f", train+val={windows.get('train', 0) + windows.get('val', 0)}"
    print(f"\nwindows: {splits} (T={dataset.horizon}, obs_dim={dataset.obs_dim}, {dataset.num_actions} actions)")
    print(f"features: {report['features_description']}")
    print(f"cache: {dataset.cache_path}")
    print(f"report: {dataset.cache_path / 'report.json'}  ({time.perf_counter() - t0:.1f} s)")


@hydra.main(config_path="../configs", config_name="curate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from _cli import run_or_exit  # recipes/_cli.py, next to this script: bad input is one line and exit 2

    run_or_exit(run, cfg, log)


if __name__ == "__main__":
    main()
