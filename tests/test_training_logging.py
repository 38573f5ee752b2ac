"""Logging through TorchRL's loggers: CSV, W&B offline (no network), none; what train_system logs."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch

from ddn_rl.systems import build_system
from ddn_rl.training import train_system
from ddn_rl.training.logging import LoggerSetupError, backend_available, close_logger, log_text, make_logger
from ddn_rl.training.synthetic import SyntheticWindows

OBS, A, T = 10, 5, 3


def small_run():
    torch.manual_seed(0)
    system = build_system("ddn_no_p", OBS, A, T, config={"latent_dim": 8, "hidden_dim": 8, "planner": {"beam_width": 2}})
    train = SyntheticWindows(num_windows=32, horizon=T, obs_dim=OBS, num_actions=A, batch_size=16)
    val = SyntheticWindows(num_windows=8, horizon=T, obs_dim=OBS, num_actions=A, split="val")
    return system, train, val


def test_csv_logger_records_losses_lr_metrics_and_throughput(tmp_path):
    logger = make_logger({"backend": "csv"}, tmp_path, "test", config={"model": {"name": "ddn_no_p"}})
    system, train, val = small_run()
    train_system(system, train, val, {"epochs": 2}, tmp_path, logger=logger, progress=False)
    log_text(logger, "curation_report", train.report)
    close_logger(logger)
    scalars = {p.stem for p in tmp_path.glob("csv/*/scalars/**/*.csv")}
    for name in ("loss_world_model", "latent_std", "success_rate", "mean_accuracy", "samples_per_s", "lr"):
        assert name in scalars, (name, scalars)
    rows = next(tmp_path.glob("csv/*/scalars/train/latent_std.csv")).read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["1", "2"]
    texts = {p.name for p in tmp_path.glob("csv/*/texts/*")}
    assert any(t.startswith("hparams") for t in texts) and any(t.startswith("curation_report") for t in texts)
    assert any(t.startswith("artifact_ddn_no_p-checkpoint") for t in texts)


def test_wandb_offline_needs_no_network(tmp_path, monkeypatch):
    def no_network(self, address, *args, **kwargs):
        if self.family in (socket.AF_INET, socket.AF_INET6):
            raise AssertionError(f"W&B offline tried to reach {address}")
        return real_connect(self, address, *args, **kwargs)

    real_connect = socket.socket.connect
    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setenv("WANDB_API_KEY", "")
    logger = make_logger({"backend": "wandb", "mode": "offline"}, tmp_path, "test", config={"seed": 0})
    try:
        system, train, val = small_run()
        train_system(system, train, val, {"epochs": 1}, tmp_path, logger=logger, progress=False)
        log_text(logger, "curation_report", train.report)
    finally:
        close_logger(logger)
    runs = list((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1 and list(runs[0].glob("*.wandb"))
    assert list((tmp_path / "wandb" / "data" / "artifacts").rglob("*")), "the checkpoint artifact was not staged"


def test_wandb_run_holds_plan_tables_the_accuracy_plot_and_the_most_missed_actions(tmp_path):
    from wandb_records import offline_runs

    from ddn_rl.training.dashboard import log_curation_report

    logger = make_logger({"backend": "wandb", "mode": "offline", "group": "g"}, tmp_path, "test")
    try:
        system, train, val = small_run()
        log_curation_report(logger, {"splits": {"train": {"total": {"videos": 3, "windows": 32}}}})
        train_system(system, train, val, {"epochs": 2}, tmp_path, logger=logger, progress=False)
    finally:
        close_logger(logger)
    (run,) = offline_runs(tmp_path)
    assert run.group == "g"
    # one example-plans table and one per-step accuracy plot per validation (epochs 1 and 2)
    tables = run.logged("val/example_plans")
    assert [step for step, _ in tables] == [1, 2] and all(v["_type"] == "table-file" for _, v in tables)
    images = run.logged("val/accuracy_by_step")
    assert [step for step, _ in images] == [1, 2] and all(v["_type"] == "image-file" for _, v in images)
    assert [step for step, _ in run.logged("val/accuracy_by_step/3")] == [1, 2]
    assert [step for step, _ in run.logged("val/success_rate")] == [1, 2]  # the scalars of the same validations
    assert run.logged("val/most_missed_actions") and run.logged("curation_report")
    assert len(run.media("images")) == 2 and all(p.suffix == ".png" and p.stat().st_size > 0 for p in run.media("images"))
    plans = json.loads(next(p for p in run.media("table") if p.name.startswith("example_plans")).read_text())
    assert plans["columns"][:7] == ["window", "task", "video", "start", "goal", "truth", "plan"]
    assert len(plans["data"]) == 8 and {row[7] for row in plans["data"]} <= {"✓", "✗"}
    assert " → " in plans["data"][0][5]  # the ground truth in words
    missed = json.loads(next(p for p in run.media("table") if p.name.startswith("most_missed")).read_text())
    assert missed["columns"][:3] == ["action", "occurrences", "missed"]
    assert [name for name, *_ in run.logged_artifacts if name.endswith("-checkpoint")] == ["ddn_no_p-checkpoint"]


def test_logger_config_errors(tmp_path):
    assert make_logger({"backend": "none"}, tmp_path, "x") is None
    with pytest.raises(ValueError, match="logger.backend"):
        make_logger({"backend": "tensorboardx"}, tmp_path, "x")
    with pytest.raises(ValueError, match="logger.mode"):
        make_logger({"backend": "wandb", "mode": "offlne"}, tmp_path, "x")
    with pytest.raises(ValueError, match=r"logger\.projet: unknown key; known keys are \['backend', "):
        make_logger({"backend": "csv", "projet": "p"}, tmp_path, "x")


@pytest.mark.parametrize("backend", ["tensorboard", "mlflow"])
def test_a_missing_optional_backend_says_what_to_install(tmp_path, backend):
    if backend_available(backend):
        pytest.skip(f"{backend} is installed")
    with pytest.raises(LoggerSetupError, match=rf"pip install 'ddn_rl\[{backend}\]'"):
        make_logger({"backend": backend}, tmp_path, "test")


@pytest.mark.skipif(not backend_available("tensorboard"), reason="tensorboard is not installed (pip install 'ddn_rl[tensorboard]')")
def test_tensorboard_logger_writes_event_files(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams.plugin_data_pb2 import HParamsPluginData

    from ddn_rl.training.dashboard import log_curation_report

    logger = make_logger({"backend": "tensorboard"}, tmp_path, "test", config={"optim": {"lr": 0.1, "betas": [0.9, 0.99]}})
    try:
        system, train, val = small_run()
        log_curation_report(logger, {"splits": {"train": {"total": {"videos": 3, "windows": 32}}}})
        train_system(system, train, val, {"epochs": 2}, tmp_path, logger=logger, progress=False)
    finally:
        close_logger(logger)
    (run,) = (tmp_path / "tensorboard").iterdir()  # <experiment>/events.* and <experiment>/<time>/events.* (hparams)
    assert list(run.glob("events.out.tfevents.*")), "no TensorBoard event file"
    (hparams_run,) = [p.parent for p in run.glob("*/events.out.tfevents.*")]
    hparams = EventAccumulator(str(hparams_run)).Reload().PluginTagToContent("hparams")["_hparams_/session_start_info"]
    assert dict(HParamsPluginData.FromString(hparams).session_start_info.hparams)["optim.lr"].number_value == 0.1
    acc = EventAccumulator(str(run), size_guidance={"images": 0, "tensors": 0, "scalars": 0}).Reload()
    tags = acc.Tags()
    assert {"val/success_rate", "train/loss", "val/accuracy_by_step/1", "lr"} <= set(tags["scalars"]), tags["scalars"]
    assert [e.step for e in acc.Scalars("val/success_rate")] == [1, 2]
    # the per-step accuracy plot of each validation: PNG images of a real size
    images = acc.Images("val/accuracy_by_step")
    assert [e.step for e in images] == [1, 2] and all(e.width > 100 and e.height > 100 for e in images)
    assert all(e.encoded_image_string.startswith(b"\x89PNG") for e in images)

    def text(tag):  # the text summaries' contents (tables are Markdown), by step
        return {e.step: e.tensor_proto.string_val[0].decode() for e in acc.Tensors(tag)}

    texts = {t.removesuffix("/text_summary") for t in tags["tensors"]}
    assert {"val/example_plans", "val/most_missed_actions", "curation_report"} <= texts, texts
    plans = text(next(t for t in tags["tensors"] if t.startswith("val/example_plans")))
    assert sorted(plans) == [1, 2]
    header, rule, *rows = plans[1].splitlines()
    assert header.startswith("| window | task | video | start | goal | truth | plan |") and len(rows) == 8
    assert all(" → " in row for row in rows) and {row.split(" | ")[7] for row in rows} <= {"✓", "✗"}
    missed = text(next(t for t in tags["tensors"] if t.startswith("val/most_missed_actions")))
    assert next(iter(missed.values())).startswith("| action | occurrences | missed |")


@pytest.mark.skipif(not backend_available("mlflow"), reason="mlflow is not installed (pip install 'ddn_rl[mlflow]')")
def test_mlflow_logger_records_metrics_tables_and_images(tmp_path, monkeypatch):
    import mlflow
    from PIL import Image

    from ddn_rl.training.dashboard import log_curation_report

    monkeypatch.delenv("MLFLOW_ALLOW_FILE_STORE", raising=False)  # make_logger sets it (MLflow >= 3.10 needs it)

    logger = make_logger({"backend": "mlflow", "group": "g"}, tmp_path, "test", config={"optim": {"lr": 0.1}})
    try:
        system, train, val = small_run()
        log_curation_report(logger, {"splits": {"train": {"total": {"videos": 3, "windows": 32}}}})
        train_system(system, train, val, {"epochs": 2}, tmp_path, logger=logger, progress=False)
    finally:
        close_logger(logger)
    assert mlflow.active_run() is None  # close_logger ended the run
    assert os.environ["MLFLOW_ALLOW_FILE_STORE"] == "true"
    client = mlflow.tracking.MlflowClient(tracking_uri=(tmp_path / "mlruns").as_uri())
    (run,) = client.search_runs([client.get_experiment_by_name("ddn_rl").experiment_id])
    assert run.info.status == "FINISHED" and run.info.run_name.startswith("ddn_rl_test")
    assert run.data.tags["group"] == "g" and run.data.params["optim.lr"] == "0.1"
    assert [m.step for m in client.get_metric_history(run.info.run_id, "val/success_rate")] == [1, 2]
    # sections kept, deeper levels with "." (the file store cannot hold both val/mean_accuracy and val/mean_accuracy/...)
    assert {"train/loss", "val/accuracy_by_step.1", "val/mean_accuracy", "val/mean_accuracy.macro_precision", "lr"} <= set(run.data.metrics)

    def files(path=None):  # every artifact file, recursively
        for a in client.list_artifacts(run.info.run_id, path):
            yield from files(a.path) if a.is_dir else [a.path]

    stored = set(files())
    assert {"tables/val_example_plans/1.csv", "tables/val_example_plans/2.csv", "tables/val_most_missed_actions/final.csv",
            "tables/curation_report/final.csv"} <= stored, stored
    assert {"images/val_accuracy_by_step/1/accuracy_by_step.png", "images/val_accuracy_by_step/2/accuracy_by_step.png"} <= stored
    local = client.download_artifacts(run.info.run_id, "", str(tmp_path / "download"))
    header, *rows = (Path(local) / "tables" / "val_example_plans" / "1.csv").read_text().splitlines()
    assert header.startswith("window,task,video,start,goal,truth,plan") and len(rows) == 8 and " → " in rows[0]
    with Image.open(Path(local) / "images" / "val_accuracy_by_step" / "1" / "accuracy_by_step.png") as image:
        assert image.format == "PNG" and min(image.size) > 100


@pytest.mark.skipif(not backend_available("mlflow"), reason="mlflow is not installed (pip install 'ddn_rl[mlflow]')")
def test_an_mlflow_run_closed_by_an_error_is_marked_failed(tmp_path):
    import mlflow

    logger = make_logger({"backend": "mlflow"}, tmp_path, "test")
    with pytest.raises(RuntimeError, match="diverged"):
        try:
            raise RuntimeError("diverged")
        finally:  # how the recipes close their logger
            close_logger(logger)
    client = mlflow.tracking.MlflowClient(tracking_uri=(tmp_path / "mlruns").as_uri())
    (run,) = client.search_runs([client.get_experiment_by_name("ddn_rl").experiment_id])
    assert run.info.status == "FAILED" and mlflow.active_run() is None


def test_an_evaluation_finds_the_group_its_training_run_logged_under(tmp_path):
    from ddn_rl.training.logging import recorded_run_group

    single, job = tmp_path / "outputs" / "train" / "ddn-T3" / "run1", tmp_path / "multirun" / "train" / "sweepA" / "3"
    for run_dir, mode, group in ((single, "RUN", "null"), (job, "MULTIRUN", "null"), (tmp_path / "named", "RUN", "mine")):
        (run_dir / ".hydra").mkdir(parents=True)
        (run_dir / ".hydra" / "config.yaml").write_text(f"logger:\n  group: {group}\n")
        (run_dir / ".hydra" / "hydra.yaml").write_text(f"hydra:\n  mode: {mode}\n")
    assert recorded_run_group(single) == "ddn-T3-run1"  # a single run is its own group
    assert recorded_run_group(job) == "multirun-train-sweepA"  # every job of a sweep shares the sweep's
    assert recorded_run_group(tmp_path / "named") == "mine"  # an explicit logger.group wins
    assert recorded_run_group(tmp_path / "elsewhere") is None  # a .pt away from its run: no group
