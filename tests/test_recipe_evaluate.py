"""recipes/evaluate.py and recipes/sweep_horizon.py end to end on a tiny data subset (subprocesses)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from recipe_modules import compose_recipe, import_recipe

ROOT = Path(__file__).resolve().parents[1]
TINY_DATA = ["data.max_videos=40", "progress=false"]

pytestmark = pytest.mark.slow  # every test evaluates a recipe-trained run (subprocesses)


def run(script: str, *overrides: str, timeout=300):
    cmd = [sys.executable, str(ROOT / "recipes" / script), *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    base = tmp_path_factory.mktemp("eval")
    cache, train_dir = base / "cache", base / "train"
    # the default logger: W&B offline (test_training_and_evaluation_are_linked_on_the_dashboard opens its files)
    proc = run("train.py", *TINY_DATA, "epochs=1", "batch_size=64", f"data.cache_root={cache}", f"hydra.run.dir={train_dir}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return base, cache, train_dir


def test_evaluate_plans_every_test_window(trained):
    base, cache, train_dir = trained
    out = base / "evaluate"
    proc = run("evaluate.py", f"checkpoint={train_dir}", "logger=csv", "bootstrap_resamples=50", f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "STAND-IN" in proc.stdout and "| SR | mAcc | mIoU |" in proc.stdout and "Walkthrough" in proc.stdout
    results = json.loads((out / "results.json").read_text())
    assert results["feature_source"] == "standin" and results["split"] == "test"
    planning = results["planning"]
    lines = (out / "predictions.jsonl").read_text().splitlines()
    assert len(lines) == planning["num_windows"] > 0
    windows = [json.loads(line)["window"] for line in lines]
    assert len(set(windows)) == len(windows)  # each window once
    for key in ("success_rate", "mean_accuracy", "miou"):
        low, high = planning["intervals"][key]
        assert low <= planning["metrics"][key] <= high
    assert (out / "accuracy_by_step.png").stat().st_size > 0


def test_evaluate_results_describe_themselves(trained, tmp_path):
    base, cache, train_dir = trained
    out = tmp_path / "described"
    proc = run("evaluate.py", f"checkpoint={train_dir}", "walkthrough=false", "logger=none", "bootstrap_resamples=50",
               f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "- Protocol: split pdpp" in proc.stdout and "bootstrap intervals over test videos" in proc.stdout
    assert "mIoU (batch of 32)" in proc.stdout
    results = json.loads((out / "results.json").read_text())
    assert results["config"]["data"]["max_videos"] == 40  # the data actually used (the training run's), not the defaults
    assert results["data"]["options_from"] == "training run config"
    evaluation = results["evaluation"]
    assert set(evaluation["protocol"]) >= {"split", "vocabulary", "time_rounding", "observation", "short_video", "features"}
    assert evaluation["interval"]["method"] == "videos" and 0 < evaluation["interval"]["num_videos"] < results["planning"]["num_windows"]
    assert evaluation["metric_variants"]["miou/batch_size"] == 32
    assert "Probabilistic plans: the K = " in proc.stdout  # DDN returns its K best plans
    assert results["uncertainty"]["k"] >= 1 and {"mode_precision", "mode_recall", "kl", "nll"} <= set(results["uncertainty"]["metrics"])
    assert results["uncertainty"]["interval"]["method"] == "videos/recomputed" and "recomputed on each resample" in proc.stdout
    low, high = results["uncertainty"]["intervals"]["kl"]
    assert low <= results["uncertainty"]["metrics"]["kl"] <= high
    assert "mIoU (cumulative, batch of 256)" in proc.stdout and evaluation["metric_variants"]["miou/cumulative_batch_size"] == 256
    row = json.loads((out / "predictions.jsonl").read_text().splitlines()[0])
    assert {"task", "video", "segments", "steps", "seconds"} <= set(row)
    assert len(row["seconds"]) == len(row["steps"]) == len(row["gt"]) and row["seconds"][0][0] <= row["seconds"][0][1]


def test_evaluate_with_another_planner(trained, tmp_path):
    # the same weights planned with the paper's queue form and λ = 1; the planner used is recorded
    base, cache, train_dir = trained
    out = tmp_path / "queue"
    proc = run("evaluate.py", f"checkpoint={train_dir}", "planner.type=queue", "planner.prior_weight=1.0", "walkthrough=false",
               "plan_samples=5", "logger=none", "bootstrap_resamples=20", f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    assert results["planner"]["type"] == "queue" and results["planner"]["prior_weight"] == 1.0
    assert results["uncertainty"]["k"] == 5 and results["uncertainty"]["weights"] == "system"  # 5 plans sampled from P, 1/5 each
    proc = run("evaluate.py", f"checkpoint={train_dir}", "planner.beam_width=0", "logger=none", f"data.cache_root={cache}",
               f"hydra.run.dir={tmp_path / 'bad'}")
    assert proc.returncode == 2 and "planner.beam_width" in proc.stderr
    proc = run("evaluate.py", f"checkpoint={train_dir}", "plan_samples=-2", "logger=none", f"data.cache_root={cache}",
               f"hydra.run.dir={tmp_path / 'bad2'}")
    assert proc.returncode == 2 and "plan_samples: must be an integer >= 0" in proc.stderr


def test_evaluate_bad_inputs_are_clear(trained, tmp_path):
    base, cache, _ = trained
    proc = run("evaluate.py", f"checkpoint={tmp_path / 'missing.pt'}", "logger=none", f"hydra.run.dir={tmp_path / 'a'}")
    assert proc.returncode == 2 and "no such file" in proc.stderr
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint")
    proc = run("evaluate.py", f"checkpoint={garbage}", "logger=none", f"hydra.run.dir={tmp_path / 'b'}")
    assert proc.returncode == 2 and "garbage.pt" in proc.stderr
    assert not (tmp_path / "b" / "results.json").exists()
    proc = run("evaluate.py", f"checkpoint={garbage}", "split=train", "logger=none", f"hydra.run.dir={tmp_path / 'c'}")
    assert proc.returncode == 2 and "split" in proc.stderr
    proc = run("evaluate.py", f"checkpoint={garbage}", "device=tpu", "logger=none", f"hydra.run.dir={tmp_path / 'd'}")
    assert proc.returncode == 2 and "device: 'tpu'" in proc.stderr


def test_sweep_horizon_plots_each_system_and_horizon(trained):
    base, cache, train_dir = trained
    out = base / "sweep"
    best = train_dir / "checkpoints" / "best.pt"  # the documented override: DDN at T=3 loaded, not trained
    proc = run("sweep_horizon.py", *TINY_DATA, "horizons=[3,4]", "epochs=1", "batch_size=64", "logger=csv", "n_resamples=50",
               f"checkpoints={{ddn: {{3: {best}}}}}", f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    got = {(r["system"], r["horizon"]) for r in results["records"]}
    assert got == {("ddn", 3), ("ddn", 4), ("retrieval", 3), ("retrieval", 4)}
    loaded = [r for r in results["records"] if r["system"] == "ddn" and r["horizon"] == 3]
    assert loaded[0]["checkpoint"] == str(best)
    # the logger gets the numbers as a table and the plot
    (table,) = out.glob("csv/*/tables/horizon_sweep/final.csv")
    assert len(table.read_text().splitlines()) == 1 + 4 and list(out.glob("csv/*/images/horizon_sweep_plot/final.png"))
    assert (out / "horizon_sweep.png").stat().st_size > 0
    md = (out / "horizon_sweep.md").read_text()
    assert "T = 4" in md and "- Protocol: split" in md and "over test videos" in md
    assert results["evaluation"]["interval"]["method"] == "videos" and "split" in results["evaluation"]["protocol"]
    # DDN returns its K best plans: its probabilistic metrics with intervals, per T
    ddn = next(r for r in results["records"] if r["system"] == "ddn" and r["horizon"] == 4)
    assert ddn["uncertainty"]["interval"]["method"] == "videos/recomputed"
    assert md.count("Probabilistic plans") == 2 and "| ModePrec | ModeRec | KL | NLL |" in md and "mode_precision" in proc.stdout


def test_training_and_evaluation_are_linked_on_the_dashboard(trained, tmp_path):
    from wandb_records import offline_runs

    import torch

    base, cache, train_dir = trained
    (training,) = offline_runs(train_dir)
    # the training run: plans in words and the per-step accuracy plot at its validation, the most-missed
    # actions and the curation report as tables, the checkpoint as an artifact
    ((_, table),) = training.logged("val/example_plans")
    assert table["_type"] == "table-file"
    plans = json.loads((training.folder / "files" / table["path"]).read_text())
    assert plans["columns"][5:7] == ["truth", "plan"] and " → " in plans["data"][0][5] and plans["data"][0][1]  # words, a task name
    ((_, image),) = training.logged("val/accuracy_by_step")
    assert image["_type"] == "image-file" and (training.folder / "files" / image["path"]).stat().st_size > 0
    assert training.logged("val/most_missed_actions") and training.logged("curation_report")
    logged = [a for a in training.logged_artifacts if a[0] == "ddn-checkpoint"]
    assert len(logged) == 1 and training.group

    out = tmp_path / "linked"
    proc = run("evaluate.py", f"checkpoint={train_dir}", "walkthrough=false", "bootstrap_resamples=20", "progress=true",
               f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    payload = torch.load(train_dir / "checkpoints" / "best.pt", weights_only=True)
    assert f"checkpoint: {train_dir / 'checkpoints' / 'best.pt'} (given as checkpoint=)" in proc.stdout
    assert f"data digest {payload['data_digest']}" in proc.stdout and "training config digest " in proc.stdout
    assert "planning test: 100%" in proc.stderr  # the progress bar
    used = json.loads((out / "results.json").read_text())["checkpoint_used"]
    assert used["epoch"] == 1 and used["data_digest"] == payload["data_digest"] and f"digest {used['training_config_digest']}" in proc.stdout
    (evaluation,) = offline_runs(out)
    assert evaluation.group == training.group  # the dashboard groups the test numbers with their training run
    assert evaluation.used_artifacts == logged  # lineage: the very artifact (name, digest) the training logged
    assert evaluation.logged("test/example_plans") and evaluation.logged("test/accuracy_by_step")
    assert evaluation.logged("test/most_missed_actions") and evaluation.logged("test/success_rate")


def test_evaluate_finds_the_newest_best_checkpoint_in_multirun_too(trained, tmp_path, monkeypatch):
    recipe = import_recipe("evaluate")
    _, _, train_dir = trained
    older = tmp_path / "outputs" / "train" / "ddn-T3" / "a"
    newer = tmp_path / "multirun" / "train" / "sweep" / "0"
    for run_dir in (older, newer):
        shutil.copytree(train_dir / "checkpoints", run_dir / "checkpoints")
    now = time.time()
    os.utime(older / "checkpoints" / "best.pt", (now - 60, now - 60))
    os.utime(newer / "checkpoints" / "best.pt", (now, now))
    monkeypatch.chdir(tmp_path)
    assert recipe.find_checkpoint(None) == newer / "checkpoints" / "best.pt"
    os.utime(older / "checkpoints" / "best.pt", (now + 60, now + 60))
    assert recipe.find_checkpoint(None) == older / "checkpoints" / "best.pt"


def test_the_documented_sweep_checkpoints_override_composes():
    # docs/evaluation.md and configs/sweep_horizon.yaml: 'checkpoints={ddn: {3: .../best.pt}}' (was "Key 'ddn' is not in struct")
    cfg = compose_recipe("sweep_horizon", "checkpoints={ddn: {3: outputs/train/ddn-T3/x/checkpoints/best.pt}}",
                         "model_overrides={ddn: {latent_dim: 16}}")
    assert cfg.checkpoints.ddn[3] == "outputs/train/ddn-T3/x/checkpoints/best.pt" and cfg.model_overrides.ddn.latent_dim == 16
