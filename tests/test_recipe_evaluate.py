"""recipes/evaluate.py and recipes/sweep_horizon.py end to end on a tiny data subset (subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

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
    proc = run("train.py", *TINY_DATA, "epochs=1", "batch_size=64", "logger=none", f"data.cache_root={cache}", f"hydra.run.dir={train_dir}")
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
    row = json.loads((out / "predictions.jsonl").read_text().splitlines()[0])
    assert {"task", "video", "segments", "steps", "seconds"} <= set(row)
    assert len(row["seconds"]) == len(row["steps"]) == len(row["gt"]) and row["seconds"][0][0] <= row["seconds"][0][1]


def test_evaluate_with_another_planner(trained, tmp_path):
    # the same weights planned with the paper's queue form and λ = 1; the planner used is recorded
    base, cache, train_dir = trained
    out = tmp_path / "queue"
    proc = run("evaluate.py", f"checkpoint={train_dir}", "planner.type=queue", "planner.prior_weight=1.0", "walkthrough=false",
               "logger=none", "bootstrap_resamples=20", f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    planner = json.loads((out / "results.json").read_text())["planner"]
    assert planner["type"] == "queue" and planner["prior_weight"] == 1.0
    proc = run("evaluate.py", f"checkpoint={train_dir}", "planner.beam_width=0", "logger=none", f"data.cache_root={cache}",
               f"hydra.run.dir={tmp_path / 'bad'}")
    assert proc.returncode == 2 and "planner.beam_width" in proc.stderr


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
    base, cache, _ = trained
    out = base / "sweep"
    proc = run("sweep_horizon.py", *TINY_DATA, "horizons=[3,4]", "epochs=1", "batch_size=64", "logger=none", "n_resamples=50",
               f"data.cache_root={cache}", f"hydra.run.dir={out}")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    got = {(r["system"], r["horizon"]) for r in results["records"]}
    assert got == {("ddn", 3), ("ddn", 4), ("retrieval", 3), ("retrieval", 4)}
    assert (out / "horizon_sweep.png").stat().st_size > 0
    md = (out / "horizon_sweep.md").read_text()
    assert "T = 4" in md and "- Protocol: split" in md and "over test videos" in md
    assert results["evaluation"]["interval"]["method"] == "videos" and "split" in results["evaluation"]["protocol"]
