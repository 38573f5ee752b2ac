"""The configs the package ships: the model presets and the structured configs registered with hydra.

- ``ddn_rl/conf/model/<name>.yaml`` (package data): the ``model`` section of every system, e.g.
  ``model/ddn.yaml`` (this project's DDN), ``model/ddn_paper.yaml``, the baselines. The library reads
  them (:func:`model_config_path`; :func:`ddn_rl.pipeline.model_config`), and hydra apps find them
  with ``hydra.searchpath: [pkg://ddn_rl.conf]`` (the recipes' configs do), so ``model=ddn`` works
  from an installed package as from the repository.
- Hydra's ConfigStore holds the structured configs of the sections whose dataclasses import no torch:
  ``data/base`` (:class:`~ddn_rl.data.curation.DataConfig`) and ``optim/base``
  (:class:`~ddn_rl.training.optim.TrainingConfig`). A YAML config extends one with
  ``defaults: [base, _self_]`` (``configs/data/default.yaml`` does), and hydra then refuses a key the
  dataclass lacks or a value of the wrong type while it composes. Importing this package registers
  them (hydra imports it when ``pkg://ddn_rl.conf`` is on its search path). The other sections
  (``model``, ``model.loss``, ``model.planner``) are checked when the library builds them
  (:func:`~ddn_rl.utils.config.build_config`).

Examples:
    >>> from hydra.core.config_store import ConfigStore
    >>> sorted(ConfigStore.instance().repo["data"]), sorted(ConfigStore.instance().repo["optim"])
    (['base.yaml'], ['base.yaml'])
    >>> model_config_path("ddn").name, sorted(p.stem for p in model_config_path("ddn").parent.glob("ddn*.yaml"))
    ('ddn.yaml', ['ddn', 'ddn_no_p', 'ddn_no_t', 'ddn_paper'])
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["CONF_DIR", "SEARCH_PATH", "model_config_path", "register_configs"]

#: the folder of the packaged configs (next to this file, in a wheel as in the repository)
CONF_DIR = Path(__file__).resolve().parent
#: what a hydra app puts in ``hydra.searchpath`` to find them
SEARCH_PATH = "pkg://ddn_rl.conf"


def model_config_path(name: str) -> Path:
    """``ddn_rl/conf/model/<name>.yaml`` (which may not exist: the caller says so)."""
    return CONF_DIR / "model" / f"{name}.yaml"


def register_configs() -> None:
    """Store the structured configs in hydra's ConfigStore (again: a no-op in effect)."""
    from hydra.core.config_store import ConfigStore

    from ddn_rl.data.curation import DataConfig
    from ddn_rl.training.optim import TrainingConfig

    store = ConfigStore.instance()
    store.store(group="data", name="base", node=DataConfig)
    store.store(group="optim", name="base", node=TrainingConfig)


register_configs()
