"""recipes/policy_in_latent_env.py end to end with tiny overrides (a small DDN trained first, a few DQN
iterations), in a subprocess like the other recipe tests."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "policy_in_latent_env.py"
TINY = [
    "data.max_videos=40", "ddn.epochs=1", "ddn.batch_size=64", "model.latent_dim=16", "model.hidden_dim=16",
    "model.prior_hidden=16", "env.num_envs=8", "dqn.iterations=2", "dqn.frames_per_batch=48",
    "dqn.updates_per_batch=2", "dqn.batch_size=32", "dqn.eps_frames=96", "policy.hidden=16", "eval.every=1",
    "eval.limit=24", "eval.batch_size=8",
]


def run_recipe(run_dir: Path, cache_root: Path, *overrides: str, timeout=600):
    cmd = [sys.executable, str(RECIPE), *TINY, f"data.cache_root={cache_root}", f"hydra.run.dir={run_dir}", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.slow
@pytest.mark.parametrize("reward", ["progress", "likelihood"])
def test_policy_recipe_smoke_run(tmp_path, reward):
    run_dir = tmp_path / "run"
    proc = run_recipe(run_dir, tmp_path / "cache", f"env.reward={reward}")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((run_dir / "results.json").read_text())
    assert results["windows"] == 24 and results["reward_scale"] > 0
    assert [e["iteration"] for e in results["evaluations"]] == [0, 1, 2]
    assert len(results["curve"]) == 2 and all(r["episodes"] == 16 for r in results["curve"])
    for row in (results["policy"], results["baselines"]["random"], results["baselines"]["beam"]):
        assert 0.0 <= row["success_rate"] <= 1.0 and row["return"] == row["return"]
    assert (run_dir / "ddn" / "checkpoints" / "best.pt").is_file()
    assert "DQN policy" in proc.stdout and "beam" in proc.stdout


@pytest.mark.slow
def test_policy_recipe_rejects_bad_options(tmp_path):
    proc = run_recipe(tmp_path / "run", tmp_path / "cache", "env.reward=dense")
    assert proc.returncode == 2 and "env.reward" in proc.stderr
