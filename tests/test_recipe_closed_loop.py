"""recipes/closed_loop.py end to end with its smoke settings: every system trained, replayed, tabled."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_modules import compose_recipe, loaded_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "closed_loop.py"
SYSTEMS = ["random", "retrieval", "ddn_no_t", "ddn", "diffusion"]


@pytest.mark.slow  # a recipe subprocess run
def test_smoke_closed_loop_writes_the_table_and_every_number(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(RECIPE), "closed_loop=smoke", f"data.cache_root={tmp_path / 'cache'}", f"hydra.run.dir={run_dir}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = (run_dir / "tables.md").read_text()
    assert "NOT the real CrossTask features" in text and "## T = 3" in text
    for label in ("Random", "Retrieval-Based", "DDN w/o T", "| DDN |", "Diffusion (PDPP-style)", "closed SR", "open SR"):
        assert label in text, label
    results = json.loads((run_dir / "results.json").read_text())
    runs = {r["system"]: r["closed_loop"] for r in results["runs"]}
    assert set(runs) == set(SYSTEMS)
    for name, r in runs.items():
        m = r["metrics"]
        assert 0.0 <= m["success_rate"] <= m["step_accuracy"] <= 1.0, name
        assert m["success_gain"] == pytest.approx(m["success_rate"] - m["open_loop_success_rate"]), name
        assert len(r["accuracy_by_step"]) == 3 and "per_window" not in r
    assert results["model_configs"]["diffusion"]["suffix_prob"] == 0.5

    # reuse_runs: the run's kept checkpoints are loaded (not retrained) and plan the same test split the same way
    again = tmp_path / "again"
    proc = subprocess.run([*cmd[:-1], f"hydra.run.dir={again}", f"reuse_runs=[{run_dir}]", "systems=[ddn,diffusion]"],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    reran = {r["system"]: r for r in json.loads((again / "results.json").read_text())["runs"]}
    for name in ("ddn", "diffusion"):
        assert reran[name]["checkpoint"] == str(run_dir / "runs" / "T3" / "seed0" / name / "checkpoints" / "best.pt")
        assert reran[name]["closed_loop"]["metrics"] == runs[name]["metrics"], name
    assert not (again / "runs" / "T3" / "seed0" / "ddn" / "checkpoints").exists()


def compose(*overrides: str):
    return compose_recipe("closed_loop", *overrides)


@pytest.fixture(scope="module")
def recipe():
    with loaded_recipe("closed_loop") as module:
        yield module


def test_presets_compose_and_bad_options_name_the_key(recipe):
    full = compose()
    assert full.systems == SYSTEMS and full.horizons == [3] and full.recurrent_state == "carry" and full.model_overrides.diffusion.suffix_prob == 0.5
    quick = compose("closed_loop=quick")
    assert quick.optim.epochs < full.optim.epochs and quick.data.video_fraction < 1.0
    for overrides, key in ((["seeds=[0,1]", "checkpoints={ddn: {3: a.pt}}"], "checkpoints"), (["checkpoints={upn: {3: a.pt}}"], "checkpoints"),
                           (["systems=[]"], "systems"), (["horizons=[0]"], "horizons"), (["recurrent_state=keep"], "recurrent_state"), (["checkpoints={ddn: a.pt}"], "checkpoints")):
        with pytest.raises(ValueError, match=key):
            recipe.check_options(compose(*overrides))
    assert recipe.check_options(compose("seeds=[0]", "checkpoints={ddn: {3: a.pt}}"))[3] == {"ddn": {3: "a.pt"}}
