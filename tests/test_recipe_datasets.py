"""The recipes on COIN and NIV (stand-in features): curate.py data=coin, compare.py data=coin|niv, bad files in one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ddn_rl.data.toy import write_toy_coin, write_toy_niv

ROOT = Path(__file__).resolve().parents[1]


def _compose(config_name: str, overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose(config_name=config_name, overrides=overrides)


@pytest.mark.parametrize("data", ["coin", "coin_pdpp", "coin_schema", "coin_p3iv", "niv", "niv_pdpp", "niv_schema", "niv_p3iv"])
def test_compare_composes_every_dataset_with_the_quick_preset(data, tmp_path):
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig
    from ddn_rl.utils.config import build_config

    cfg = _compose("compare", [f"data={data}", "compare=quick", f"data.annotations_root={tmp_path}"])
    config = build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)
    assert config.dataset == data.split("_")[0] and config.video_fraction == 0.2 and cfg.optim.epochs == 3
    assert config.features == "standin"


@pytest.mark.parametrize("preset", ["compare", "closed_loop", "variable_horizon"])
def test_the_quick_subset_of_a_niv_sized_dataset_has_validation_windows(preset, tmp_path):
    """NIV has ~30 videos a task: a fifth of them left no validation windows; the quick presets' floor keeps 15."""
    from ddn_rl.data.curation import NON_CURATION_KEYS, CurationConfig, count_windows
    from ddn_rl.data.releases import load_release
    from ddn_rl.utils.config import build_config

    root = write_toy_niv(tmp_path / "niv", videos_per_task=30, seed=0)
    cfg = _compose(preset, ["data=niv", f"{preset}=quick", f"data.annotations_root={root}"])
    config = build_config(CurationConfig, cfg.data, "data", ignore=NON_CURATION_KEYS)
    release = load_release(config)
    for horizon in (3, 4):
        counts = count_windows(release, config, horizon)
        assert min(counts["train"], counts["val"], counts["test"]) > 0, (horizon, counts)
    fifth = build_config(CurationConfig, {**cfg.data, "min_videos_per_task": 0}, "data", ignore=NON_CURATION_KEYS)
    assert count_windows(release, fifth, 3)["val"] == 0  # what the floor mends


@pytest.mark.slow  # recipe subprocess runs
def test_curate_recipe_on_coin_and_a_truncated_coin_json(tmp_path):
    root = write_toy_coin(tmp_path / "coin", num_tasks=3, videos_per_task=8, seed=4)
    cmd = [sys.executable, str(ROOT / "recipes" / "curate.py"), "data=coin", f"data.annotations_root={root}", "horizon=3",
           f"data.cache_root={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / 'run'}", "progress=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Curation report: T=3" in proc.stdout and "ToyTask0" in proc.stdout and "stand-in" in proc.stdout
    assert "curating COIN windows" in proc.stdout + proc.stderr and f"cache: {tmp_path / 'cache' / 'coin'}" in proc.stdout
    assert "videos_without_segments=1" in proc.stdout
    path = root / "COIN.json"
    path.write_bytes(path.read_bytes()[:-25])
    bad = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    lines = [line for line in bad.stderr.splitlines() if line.strip()]
    assert bad.returncode == 2 and len(lines) == 1, bad.stderr[-2000:]
    assert lines[0].startswith(f"error: {path}:1:") and "not valid JSON" in lines[0] and "truncated" in lines[0]
    assert "Traceback" not in bad.stderr + bad.stdout


@pytest.mark.slow  # recipe subprocess runs
@pytest.mark.parametrize("data", ["coin", "niv"])
def test_compare_smoke_runs_on_the_stand_ins_of_each_dataset(data, tmp_path):
    root = (write_toy_coin(tmp_path / "coin", num_tasks=3, videos_per_task=10, seed=0) if data == "coin"
            else write_toy_niv(tmp_path / "niv", videos_per_task=8, seed=0))
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "recipes" / "compare.py"), "compare=smoke", f"data={data}", f"data.annotations_root={root}",
           f"data.cache_root={tmp_path / 'cache'}", f"hydra.run.dir={run_dir}", "logger=none",
           "planning_systems=[random,retrieval,ddn]", "walkthrough_systems=[ddn]"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    label = {"coin": "COIN", "niv": "NIV"}[data]
    text = (run_dir / "tables.md").read_text()
    assert f"Data: {label}." in text and f"NOT the real {label} features" in text and f"split {label}, " in text
    results = json.loads((run_dir / "results.json").read_text())
    assert results["data"]["3"]["dataset"] == data and results["data"]["3"]["feature_source"] == "standin"
    if data == "coin":  # COIN's step ids: the largest id of the file
        db = json.loads((root / "COIN.json").read_text())["database"]
        expected = max(int(a["id"]) for e in db.values() for a in e["annotation"])
    else:
        expected = 48  # the toy's tasks have NIV's step counts
    assert results["data"]["3"]["num_actions"] == expected
    assert {r["system"] for r in results["runs"]} == {"random", "retrieval", "ddn"}
