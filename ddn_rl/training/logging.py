"""Experiment logging through TorchRL's loggers (``torchrl.record.loggers.get_logger``).

:func:`make_logger` builds the logger a ``logger`` config asks for:

- ``backend: wandb`` (default) with ``mode: offline`` (default: no account, no network; the run is
  written under ``<run_dir>/wandb`` and can be uploaded later with ``wandb sync``), ``online`` (needs
  ``wandb login``) or ``disabled``;
- ``backend: csv``: TorchRL's ``CSVLogger`` under ``<run_dir>/csv``;
- ``backend: tensorboard``: TorchRL's ``TensorboardLogger`` under ``<run_dir>/tensorboard`` (optional:
  ``pip install 'ddn_rl[tensorboard]'``);
- ``backend: mlflow``: TorchRL's ``MLFlowLogger`` with a file store under ``<run_dir>/mlruns``, artifacts
  under ``<run_dir>/mlartifacts`` (optional: ``pip install 'ddn_rl[mlflow]'``);
- ``backend: none``: no logger (every helper here accepts ``None``).

The helpers :func:`log_scalars`, :func:`log_text`, :func:`log_table`, :func:`log_image`,
:func:`log_artifact` and :func:`use_artifact` work with any of them: W&B gets its own tables, images
and artifacts; TensorBoard gets text (tables as Markdown) and images; CSV gets ``tables/*.csv`` and
``images/*.png`` files next to its scalars; MLflow gets text and image artifacts.

Examples:
    >>> import tempfile
    >>> logger = make_logger({"backend": "csv"}, tempfile.mkdtemp(), "demo")
    >>> log_scalars(logger, {"train/loss": 1.5, "val/acc": torch.tensor([0.5, 0.25])}, step=1)
    >>> sorted(logger.experiment.scalars)
    ['train/loss', 'val/acc/0', 'val/acc/1']
    >>> log_table(logger, "plans", ["window", "plan"], [[0, "a → b"]], step=1)
    >>> print(open(os.path.join(logger.experiment.log_dir, "tables", "plans", "1.csv")).read().strip())
    window,plan
    0,a → b
    >>> make_logger({"backend": "none"}, tempfile.mkdtemp(), "demo") is None
    True
"""

from __future__ import annotations

import csv
import dataclasses
import importlib.util
import io
import json
import logging
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from ddn_rl.utils.config import build_config, config_dict

log = logging.getLogger(__name__)

BACKENDS = ("wandb", "csv", "tensorboard", "mlflow", "none")
#: optional backends: the module each needs and the pip extra that installs it
OPTIONAL_BACKENDS = {"tensorboard": ("tensorboard", "tensorboard"), "mlflow": ("mlflow", "mlflow")}
#: the class name of each TorchRL logger, by backend
_LOGGER_CLASSES = {"WandbLogger": "wandb", "CSVLogger": "csv", "TensorboardLogger": "tensorboard", "MLFlowLogger": "mlflow"}
#: W&B location variables the user set before this module was imported (those are respected)
_USER_WANDB_ENV = {k: os.environ[k] for k in ("WANDB_CACHE_DIR", "WANDB_DATA_DIR", "WANDB_SILENT", "WANDB_CONSOLE") if k in os.environ}
WANDB_MODES = ("offline", "online", "disabled")


@dataclass
class LoggerConfig:
    """The ``logger`` section (``configs/logger/*.yaml``) as a structured config (keys and types checked)."""

    backend: Any = "wandb"  # wandb | csv | tensorboard | mlflow | none (null / false: none)
    mode: str = "offline"  # W&B: offline | online | disabled
    project: str | None = None  # W&B project (default ddn_rl)
    group: str | None = None  # null: the run, or its -m sweep
    exp_name: str | None = None  # prefix of the generated experiment name (default ddn_rl)
    log_env_packages: bool = False
    tags: list[str] = field(default_factory=list)


LOGGER_KEYS = tuple(f.name for f in dataclasses.fields(LoggerConfig))


class LoggerSetupError(RuntimeError):
    """The experiment logger could not be started (e.g. W&B online without a login)."""


def _as_dict(cfg: Any) -> dict:
    if cfg is None:
        return {}
    if not isinstance(cfg, dict) and hasattr(cfg, "items"):
        from omegaconf import OmegaConf

        return OmegaConf.to_container(cfg, resolve=True)
    return dict(cfg)


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """Scalars as floats; vectors ``v`` become ``name/0``, ``name/1`` ...; non-numbers are dropped.

    Examples:
        >>> flatten_metrics({"a": torch.tensor(2.0), "b": [1, 2], "c": "x"}, prefix="train/")
        {'train/a': 2.0, 'train/b/0': 1.0, 'train/b/1': 2.0}
    """
    out: dict[str, float] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu()
            value = value.item() if value.numel() == 1 else value.flatten().tolist()
        if isinstance(value, bool):
            value = float(value)
        if isinstance(value, (int, float)):
            out[name] = float(value)
        elif isinstance(value, (list, tuple)) and all(isinstance(v, (int, float)) for v in value):
            out.update({f"{name}/{i}": float(v) for i, v in enumerate(value)})
    return out


def backend_available(backend: str) -> bool:
    """Whether the package an optional backend needs is installed (always True for the others).

    Examples:
        >>> backend_available("csv")
        True
    """
    module = OPTIONAL_BACKENDS.get(backend, (None,))[0]
    return module is None or importlib.util.find_spec(module) is not None


def backend_of(logger) -> str:
    """``'wandb'``, ``'csv'``, ``'tensorboard'``, ``'mlflow'`` (``'none'`` for None, ``'other'`` otherwise)."""
    if logger is None:
        return "none"
    return _LOGGER_CLASSES.get(type(logger).__name__, "other")


def flatten_config(config: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested config as ``{"a.b": value}`` with numbers, strings and booleans (anything else as text),
    what TensorBoard's and MLflow's hyper-parameter tables take.

    Examples:
        >>> flatten_config({"optim": {"lr": 0.1, "betas": [0.9, 0.99]}, "resume": None})
        {'optim.lr': 0.1, 'optim.betas': '[0.9, 0.99]', 'resume': 'None'}
    """
    out: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(flatten_config(value, prefix=f"{name}."))
        elif isinstance(value, (bool, int, float, str)):
            out[name] = value
        else:
            out[name] = str(value)
    return out


def make_logger(cfg: Mapping[str, Any] | None, run_dir: str | os.PathLike, exp_name: str, config: Mapping | None = None,
                group: str | None = None):
    """The TorchRL logger ``cfg`` asks for, writing under ``run_dir`` (None for ``backend: none``).

    ``config`` (the resolved run config) is logged as the run's hyper-parameters. ``group`` is the
    run's W&B group (MLflow: a ``group`` tag) when ``cfg`` sets none (see :func:`run_group`).
    """
    from torchrl.record.loggers import generate_exp_name, get_logger

    cfg = config_dict(build_config(LoggerConfig, cfg, "logger"))
    backend = cfg.get("backend", "wandb")
    backend = "none" if backend in (None, "", False) else str(backend)
    if backend not in BACKENDS:
        raise ValueError(f"logger.backend: {backend!r} is not one of {list(BACKENDS)}")
    if backend == "none":
        return None
    if not backend_available(backend):
        module, extra = OPTIONAL_BACKENDS[backend]
        raise LoggerSetupError(f"logger.backend={backend}: the {module!r} package is not installed "
                               f"(pip install 'ddn_rl[{extra}]'), or use logger=wandb / csv / none")
    run_dir = Path(run_dir)
    name = generate_exp_name(str(cfg.get("exp_name") or "ddn_rl"), exp_name)
    group = cfg.get("group") or group
    if backend == "csv":
        logger = get_logger("csv", logger_name=str(run_dir / "csv"), experiment_name=name)
    elif backend == "tensorboard":
        logger = get_logger("tensorboard", logger_name=str(run_dir / "tensorboard"), experiment_name=name)
    elif backend == "mlflow":
        logger = _make_mlflow_logger(cfg, run_dir, name, group)
    else:
        return _make_wandb_logger(cfg, run_dir, name, group, config)
    if config is not None:
        hparams = _as_dict(config)
        logger.log_hparams(flatten_config(hparams) if backend in ("tensorboard", "mlflow") else hparams)
    return logger


def _make_mlflow_logger(cfg: dict, run_dir: Path, name: str, group: str | None):
    """TorchRL's ``MLFlowLogger`` on a file store at ``<run_dir>/mlruns`` (what ``get_logger`` builds), its
    artifacts (tables, images) under ``<run_dir>/mlartifacts``.

    MLflow >= 3.10 keeps the file store in maintenance mode and refuses it unless
    ``MLFLOW_ALLOW_FILE_STORE=true``; that is set here unless the user set it. The file store needs no
    database (a SQLite store needs SQLAlchemy and alembic and takes ~10 s to create its tables per run)
    and ``mlflow ui --backend-store-uri <run_dir>/mlruns`` opens it (docs/training.md, "Logging")."""
    from torchrl.record.loggers import get_logger

    os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    tags = {"group": group} if group else {}
    tags.update({f"tag.{t}": "true" for t in cfg.get("tags") or []})
    store = run_dir / "mlruns"
    try:
        # artifacts beside the store, not in it (TorchRL's default, the store's root, reads there as a broken experiment)
        logger = get_logger("mlflow", logger_name=str(store), experiment_name=str(cfg.get("project") or "ddn_rl"),
                            mlflow_kwargs={"artifact_location": (run_dir / "mlartifacts").resolve().as_uri()})
        import mlflow

        # run tags (TorchRL's ``tags`` are the experiment's, set only when it is created)
        mlflow.set_tags({"mlflow.runName": name, **tags})
    except Exception as err:  # MlflowException (e.g. a refused file store), OSError
        raise LoggerSetupError(f"logger: could not start MLflow on the file store {store}: {err}") from err
    return logger


def _make_wandb_logger(cfg: dict, run_dir: Path, name: str, group: str | None, config: Mapping | None):
    from torchrl.record.loggers import get_logger

    mode = cfg.get("mode", "offline")
    if mode not in WANDB_MODES:
        raise ValueError(f"logger.mode: {mode!r} is not one of {list(WANDB_MODES)}")
    wandb_dir = run_dir / "wandb"
    wandb_dir.mkdir(parents=True, exist_ok=True)
    os.environ["WANDB_DIR"] = str(run_dir)
    os.environ["WANDB_MODE"] = mode
    # keep artifact staging and caches inside the run: nothing outside it is written
    defaults = {"WANDB_CACHE_DIR": str(wandb_dir / "cache"), "WANDB_DATA_DIR": str(wandb_dir / "data"),
                "WANDB_SILENT": "true", "WANDB_CONSOLE": "off"}
    for key, value in defaults.items():
        os.environ[key] = _USER_WANDB_ENV.get(key, value)
    if mode != "online":
        os.environ.setdefault("WANDB_DISABLE_GIT", "true")
    try:
        return get_logger(
            "wandb",
            logger_name=str(run_dir),
            experiment_name=name,
            wandb_kwargs={
                "mode": mode,
                "offline": mode == "offline",
                "project": cfg.get("project") or "ddn_rl",
                "group": group,
                "tags": list(cfg.get("tags") or []),
                "config": _as_dict(config) if config is not None else None,
                "log_env_packages": bool(cfg.get("log_env_packages", False)),
            },
        )
    except Exception as err:  # wandb raises its own error types (UsageError, CommError ...)
        hint = " (logger.mode=online needs `wandb login` or WANDB_API_KEY; use logger.mode=offline)" if mode == "online" else ""
        raise LoggerSetupError(f"logger: could not start W&B in {mode} mode: {err}{hint}") from err


def run_group(run_dir: str | os.PathLike, multirun: bool = False) -> str:
    """The dashboard group of a training run: for a single run the run itself (its evaluations join it,
    see ``recipes/evaluate.py``), for a job of a ``-m`` sweep the sweep (every job of the sweep shares it).

    Examples:
        >>> run_group("outputs/train/ddn-T3/2024-01-02_03-04-05-000001")
        'ddn-T3-2024-01-02_03-04-05-000001'
        >>> run_group("multirun/train/2024-01-02_03-04-05-000001/3", multirun=True)
        'multirun-train-2024-01-02_03-04-05-000001'
    """
    run_dir = Path(run_dir)
    return "-".join(run_dir.parent.parts[-3:] if multirun else run_dir.parts[-2:])


def current_run_group(run_dir: str | os.PathLike) -> str:
    """:func:`run_group` of the hydra job running now (a single run when no hydra job is running)."""
    from hydra.core.hydra_config import HydraConfig

    multirun = HydraConfig.initialized() and str(HydraConfig.get().mode).endswith("MULTIRUN")
    return run_group(run_dir, multirun=multirun)


def recorded_run_group(run_dir: str | os.PathLike) -> str | None:
    """The group a finished or running training run in ``run_dir`` logs under: its ``logger.group``, else
    :func:`run_group` (read from the run's ``.hydra/`` files; None without them)."""
    from omegaconf import OmegaConf

    hydra_dir = Path(run_dir) / ".hydra"
    if not (hydra_dir / "config.yaml").is_file():
        return None
    try:
        config = OmegaConf.load(hydra_dir / "config.yaml")
        explicit = OmegaConf.select(config, "logger.group", default=None)
        hydra = OmegaConf.load(hydra_dir / "hydra.yaml") if (hydra_dir / "hydra.yaml").is_file() else None
        mode = OmegaConf.select(hydra, "hydra.mode", default=None) if hydra is not None else None
    except Exception as err:  # noqa: BLE001 - a damaged .hydra file: no group, said so
        log.warning("%s: cannot read the run's group (%s)", hydra_dir, err)
        return None
    return str(explicit) if explicit else run_group(run_dir, multirun=str(mode).endswith("MULTIRUN"))


def mlflow_metric_name(name: str) -> str:
    """``name`` as an MLflow metric: its first ``/`` (the section: ``train/``, ``val/``, ``test/``) kept,
    later ones as ``.``. MLflow's file store keeps a metric in the file ``metrics/<name>``, so
    ``val/mean_accuracy`` (a file) and ``val/mean_accuracy/macro_precision`` (a file in a directory of the
    same path) cannot both exist there.

    Examples:
        >>> mlflow_metric_name("val/mean_accuracy/macro_precision"), mlflow_metric_name("train/loss"), mlflow_metric_name("lr")
        ('val/mean_accuracy.macro_precision', 'train/loss', 'lr')
    """
    section, sep, rest = name.partition("/")
    return section + sep + rest.replace("/", ".")


def log_scalars(logger, metrics: Mapping[str, Any], step: int | None = None) -> None:
    """Log every number of ``metrics`` (vectors expanded, see :func:`flatten_metrics`)."""
    if logger is None:
        return
    flat = flatten_metrics(metrics)
    backend = backend_of(logger)
    if backend == "mlflow":
        flat = {mlflow_metric_name(k): v for k, v in flat.items()}
    if backend in ("wandb", "mlflow"):
        logger.log_metrics(flat, step=step)  # one W&B history row, one MLflow call
        return
    for name, value in flat.items():
        logger.log_scalar(name, value, step=step)


def log_text(logger, name: str, text: str | Mapping) -> None:
    """Log a text (a mapping is written as indented JSON)."""
    if logger is None:
        return
    if not isinstance(text, str):
        text = json.dumps(text, indent=2, sort_keys=True, default=str)
    backend = backend_of(logger)
    if backend == "wandb":
        logger.experiment.summary[name] = text
        return
    if backend == "mlflow":
        import mlflow

        mlflow.log_text(text, f"texts/{name}.txt")
        return
    experiment = getattr(logger, "experiment", None)
    if hasattr(experiment, "add_text"):
        experiment.add_text(name, text)


def _csv_text(columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(columns))
    writer.writerows([list(r) for r in rows])
    return buf.getvalue()


def _markdown_table(columns: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    cell = lambda v: str(v).replace("|", "\\|").replace("\n", " ")  # noqa: E731
    lines = ["| " + " | ".join(cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _file_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def log_table(logger, name: str, columns: Sequence[str], rows: Sequence[Sequence[Any]], step: int | None = None) -> None:
    """Log a table: a ``wandb.Table``; CSV: ``<experiment>/tables/<name>/<step>.csv``; TensorBoard: a
    Markdown text; MLflow: a CSV artifact."""
    if logger is None:
        return
    columns, rows = [str(c) for c in columns], [list(r) for r in rows]
    if any(len(r) != len(columns) for r in rows):
        raise ValueError(f"log_table({name!r}): every row must have the {len(columns)} columns {columns}")
    backend = backend_of(logger)
    label = "final" if step is None else str(step)
    if backend == "wandb":
        import wandb

        logger.log_metrics({name: wandb.Table(columns=columns, data=rows)}, step=step)  # TorchRL's per-prefix steps
    elif backend == "csv":
        from ddn_rl.utils.io import atomic_write_text

        atomic_write_text(Path(logger.experiment.log_dir) / "tables" / _file_name(name) / f"{label}.csv", _csv_text(columns, rows))
    elif backend == "tensorboard":
        logger.experiment.add_text(name, _markdown_table(columns, rows), global_step=step)
    elif backend == "mlflow":
        import mlflow

        mlflow.log_text(_csv_text(columns, rows), f"tables/{_file_name(name)}/{label}.csv")


def log_image(logger, name: str, path: str | os.PathLike, step: int | None = None) -> None:
    """Log a PNG: a ``wandb.Image``; CSV: a copy at ``<experiment>/images/<name>/<step>.png``; TensorBoard:
    an image summary; MLflow: an image artifact."""
    if logger is None:
        return
    path = Path(path)
    backend = backend_of(logger)
    label = "final" if step is None else str(step)
    if backend == "wandb":
        import wandb

        logger.log_metrics({name: wandb.Image(str(path))}, step=step)
    elif backend == "csv":
        from ddn_rl.utils.io import atomic_save

        atomic_save(Path(logger.experiment.log_dir) / "images" / _file_name(name) / f"{label}.png",
                    lambda tmp: shutil.copyfile(path, tmp))
    elif backend == "tensorboard":
        from matplotlib.image import imread

        logger.experiment.add_image(name, imread(str(path))[..., :3], global_step=step, dataformats="HWC")
    elif backend == "mlflow":
        import mlflow

        mlflow.log_artifact(str(path), artifact_path=f"images/{_file_name(name)}/{label}")


def _checkpoint_artifact(path: Path, name: str, kind: str, metadata: Mapping | None):
    import wandb

    artifact = wandb.Artifact(name=name, type=kind, metadata=dict(metadata or {}))
    artifact.add_file(str(path))
    return artifact


def log_artifact(logger, path: str | os.PathLike, name: str, kind: str = "model", metadata: Mapping | None = None) -> None:
    """Attach a file to the run: a W&B artifact (kept locally in offline mode), else its path as text."""
    if logger is None:
        return
    path = Path(path)
    if backend_of(logger) == "wandb":
        logger.experiment.log_artifact(_checkpoint_artifact(path, name, kind, metadata))
        return
    log_text(logger, f"artifact_{name}", str(path.resolve()))


def use_artifact(logger, path: str | os.PathLike, name: str, kind: str = "model", metadata: Mapping | None = None) -> None:
    """Record that the run reads the file at ``path`` (e.g. the checkpoint an evaluation plans with).

    W&B: ``run.use_artifact`` of an artifact with the ``name`` and the contents the training run logged
    it with (the same digest), so the dashboard links the two runs (artifact lineage). W&B refuses
    ``use_artifact`` offline; there the run records what ``use_artifact`` of a new artifact records
    online (the artifact, marked to be used once committed), which ``wandb sync`` uploads as the run's
    input. The path is also written to the run's summary (``input_<name>``). Other backends: the path as
    text (``input_<name>``).
    """
    if logger is None:
        return
    path = Path(path)
    if backend_of(logger) != "wandb":
        log_text(logger, f"input_{name}", str(path.resolve()))
        return
    run = logger.experiment
    artifact = _checkpoint_artifact(path, name, kind, metadata)
    run.summary[f"input_{name}"] = str(path.resolve())
    if not getattr(run.settings, "_offline", False):
        run.use_artifact(artifact)
        return
    record_use = getattr(run, "_log_artifact", None)  # what use_artifact(draft artifact) calls online
    if record_use is None:
        log.warning("this wandb version offers no offline use of artifacts: %s is named in the summary only", path)
        return
    record_use(artifact, is_user_created=True, use_after_commit=True)


def close_logger(logger) -> None:
    """Flush and close a logger (W&B: finish the run; MLflow: end the run, ``FAILED`` when called while an
    exception propagates, e.g. from a ``finally`` block, else ``FINISHED``)."""
    if logger is None:
        return
    try:
        logger.close()
        if backend_of(logger) == "mlflow":  # TorchRL's close leaves the MLflow run active (RUNNING)
            import mlflow

            mlflow.end_run(status="FAILED" if sys.exc_info()[0] is not None else "FINISHED")
    except Exception:  # noqa: BLE001 - closing must not hide the run's real outcome
        log.exception("closing the logger failed")
