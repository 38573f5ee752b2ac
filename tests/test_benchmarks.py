"""The benchmark scripts run and write their JSON (smoke sizes; no timing is asserted)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow  # benchmark smoke runs (subprocesses)


def run(script: str, *args: str, tmp_path: Path):
    env = {**os.environ, "DDN_RL_CACHE": str(tmp_path / "cache")}  # never the user's cache
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT, env=env)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    return proc


def test_plan_benchmark_smoke(tmp_path):
    out = tmp_path / "plan.json"
    run("plan.py", "--quick", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    assert {row["batch"] for row in result["beam"]} == {1, 64}
    assert {row["torch_threads"] for row in result["queue"]} >= {1}
    (key,) = result["speedup_over_queue"]
    assert result["speedup_over_queue"][key] > 0 and len(result["speedup_over_queue_per_round"][key]) == 2
    assert result["beam"][0]["flops_per_plan"]["total"] > 0
    assert {(row["batch"], row["samples_per_query"]) for row in result["diffusion"]} == {(1, 1), (1, 2)}
    assert all(row["plans_per_s"] > 0 and row["beam_over_diffusion"] > 0 for row in result["diffusion"])
    (cem,) = result["cem"]["rows"]  # TorchRL's CEMPlanner beside the beam, in the same run
    assert cem["batch"] == 1 and cem["plans_per_s"] > 0 and cem["beam_over_cem"] > 0 and len(cem["times_s"]) == 2


def test_plan_bound_benchmark_smoke(tmp_path):
    if subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True).returncode != 0:
        pytest.skip("the baseline is imported from the git history, which this checkout lacks")
    out = tmp_path / "plan_bound.json"
    run("plan_bound.py", "--quick", "--sections", "split", "batch1", "--configs", "default", "--baseline", "HEAD", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    split = result["split"]["default"]
    assert split["plans_equal_to_baseline"] and split["over_bound_cpu"] > 0 and len(split["new"]["wall_s"]) == 2
    assert split["mflop_per_plan"] < split["baseline_mflop_per_plan"]  # goal_term=final steps only the survivors
    assert result["batch1"]["default"]["speedup_wall"] > 0 and "load_average_before" in result["split"]["_run"]


def test_train_benchmark_smoke(tmp_path):
    out = tmp_path / "train.json"
    run("train.py", "--steps", "2", "--repeats", "1", "--batch-size", "16", "--obs-dim", "32", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    assert result["ratio_library_over_plain"] > 0 and result["batch_size"] == 16


def test_metrics_speed_and_uncertainty_coverage_smoke(tmp_path):
    out = tmp_path / "speed.json"
    run("metrics_speed.py", "--quick", "--out", str(out), tmp_path=tmp_path)
    assert set(json.loads(out.read_text())["seconds"]) >= {"uncertainty_resamples", "planning_metrics"}
    cov = tmp_path / "cov.json"
    run("uncertainty_interval_coverage.py", "--datasets", "3", "--resamples", "20", "--truth-sets", "5", "--out", str(cov),
        tmp_path=tmp_path)
    result = json.loads(cov.read_text())
    assert set(result["runs"][0]["coverage"]) == {"per_window", "percentile", "t_sd"}


def test_action_contrast_blocks_benchmark_smoke(tmp_path):
    out = tmp_path / "acb.json"
    run("action_contrast_blocks.py", "--batch-size", "8", "--obs-dim", "32", "--steps", "1", "--repeats", "1", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    check = result["loss_action_contrast_check"]
    assert check["blocks"] == pytest.approx(check["one_pass"], rel=1e-5) and result["ratio_one_pass_over_blocks"] > 0
    assert check["kernel"] == pytest.approx(check["blocks"], rel=1e-5) and result["ratio_blocks_over_kernel"] > 0


def test_ddn_step_parts_benchmark_smoke(tmp_path):
    out = tmp_path / "parts.json"
    run("ddn_step_parts.py", "--batch-size", "8", "--obs-dim", "32", "--steps", "1", "--repeats", "1", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    check = result["loss_goal_contrast_check"]
    assert check["default"] == pytest.approx(check["plain_rollout"], rel=1e-5)
    assert set(result["median_step_s"]) == {"default", "plain_rollout", "no_goal_contrast", "no_action_contrast", "neither"}


def test_compare_time_benchmark_smoke(tmp_path):
    """This checkout against itself on the smoke preset (two systems): both runs recorded, the same tables."""
    out = tmp_path / "compare_time.json"
    run("compare_time.py", "--before", str(ROOT), "--preset", "smoke", "--rounds", "1", "--out", str(out),
        "--override", "planning_systems=[random,retrieval]", "--override", "walkthrough_systems=[]", tmp_path=tmp_path)
    result = json.loads(out.read_text())
    assert result["complete"] and set(result["median_wall_s"]) == {"before", "after"}
    assert result["tables_identical_before_vs_after"] is True
    assert {"retrieval", "random"} == set(result["runs"]["after"][0]["per_system_s"])


def test_system_steps_benchmark_smoke(tmp_path):
    """This checkout against itself (HEAD) on synthetic windows: both versions timed, the same losses."""
    out = tmp_path / "steps.json"
    run("system_steps.py", "--toy", "--systems", "causal_infogan", "--steps", "1", "--rounds", "1",
        "--baseline", "HEAD", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    assert set(result["systems"]) == {"causal_infogan"}
    for row in result["systems"].values():
        assert row["losses_equal"] is True and row["new_step_s"] > 0 and row["baseline_step_s"] > 0


def test_batch_ops_benchmark_smoke(tmp_path):
    out = tmp_path / "ops.json"
    run("batch_ops.py", "--scale", "0.01", "--calls", "1", "--repeats", "1", "--toy-data", "--out", str(out), tmp_path=tmp_path)
    result = json.loads(out.read_text())
    rows = [*result["input_check"].values(), *result["pick_steps"].values(), result["window_goal"], result["window_frames"]]
    assert len(rows) == 6 and all(row["same_result"] and row["old_ms"] > 0 and row["new_ms"] > 0 for row in rows)
