"""recipes/train.py end to end (like TorchRL's test_sota.py): hydra overrides, a tiny data subset.

The smoke command of docs/training.md runs in a subprocess; the bad-input cases call the recipe's
``run`` in-process on a hydra-composed config (same code path, without paying the start-up each time).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_modules import compose_recipe, import_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "train.py"
TINY = ["data.max_videos=40", "epochs=1", "batch_size=64", "progress=false"]


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def run_recipe(run_dir: Path, cache_root: Path, *overrides: str, timeout=240):
    cmd = [sys.executable, str(RECIPE), *TINY, f"data.cache_root={cache_root}", f"hydra.run.dir={run_dir}", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, cache_root):
    run_dir = tmp_path_factory.mktemp("smoke") / "run"
    proc = run_recipe(run_dir, cache_root, "logger=csv")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return run_dir, proc


@pytest.mark.slow  # recipe subprocess runs
def test_smoke_run_writes_results_and_checkpoints(smoke_run):
    run_dir, proc = smoke_run
    results = json.loads((run_dir / "results.json").read_text())
    assert f"results: {run_dir / 'results.json'}" in proc.stdout
    assert results["system"] == "ddn" and results["horizon"] == 3
    assert results["feature_source"] == "standin"
    assert results["config"]["model"]["loss"]["alpha"] == 0.001 and results["config"]["epochs"] == 1
    assert "splits" in results["data_report"]
    for key in ("success_rate", "mean_accuracy", "miou", "loss"):
        assert key in results["val_metrics"]
    assert Path(results["checkpoint"]).is_file() and Path(results["last_checkpoint"]).is_file()
    assert list(run_dir.glob("csv/*/scalars/val/success_rate.csv"))


@pytest.fixture(scope="module")
def recipe():
    return import_recipe("train")


def compose(*overrides: str):
    return compose_recipe("train", *TINY, "logger=none", *overrides)


@pytest.mark.slow  # recipe subprocess runs
def test_resume_continues_and_mismatches_are_refused(recipe, smoke_run, cache_root, tmp_path, monkeypatch):
    run_dir, _ = smoke_run
    monkeypatch.chdir(tmp_path)
    path = recipe.run(compose(f"data.cache_root={cache_root}", "epochs=2", f"resume={run_dir}"))
    results = json.loads(path.read_text())
    assert results["epochs_run"] == 2 and results["resumed_from"].endswith("last.pt")
    fresh = tmp_path / "refused"  # each refused run in a fresh directory (tmp_path now holds a run's files)
    fresh.mkdir()
    monkeypatch.chdir(fresh)
    with pytest.raises(ValueError, match="model.name|name"):
        recipe.run(compose(f"data.cache_root={cache_root}", "model=ddn_no_t", f"resume={run_dir}"))
    truncated = tmp_path / "truncated.pt"
    data = (run_dir / "checkpoints" / "last.pt").read_bytes()
    truncated.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError, match="truncated"):
        recipe.run(compose(f"data.cache_root={cache_root}", f"resume={truncated}"))
    with pytest.raises(FileNotFoundError, match="resume"):
        recipe.run(compose(f"data.cache_root={cache_root}", f"resume={tmp_path / 'nope.pt'}"))


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["+model.latent_size=3"], r"latent_size"),
        (["model.loss.action_input=gumbel"], r"model.loss.action_input"),
        (["optim.lr=-1"], r"optim.lr"),
        (["+optim.momentum=0.9"], r"momentum"),
        (["device=tpu"], r"device"),
        (["horizon=0"], r"horizon"),
        (["data.vocabulary=7"], r"data.vocabulary"),
        (["logger.backend=tensorboardx"], r"logger.backend"),
        (["threads=0"], r"threads"),
    ],
)
def test_bad_config_values_are_named_and_leave_no_results(recipe, cache_root, tmp_path, monkeypatch, overrides, match):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=match):
        recipe.run(compose(f"data.cache_root={cache_root}", *overrides))
    assert not (tmp_path / "results.json").exists()


@pytest.mark.slow  # recipe subprocess runs
def test_unknown_top_level_key_is_rejected_by_hydra(tmp_path, cache_root):
    proc = run_recipe(tmp_path / "run", cache_root, "epoch=3")
    assert proc.returncode == 1 and "epoch" in proc.stderr  # hydra's refusal: status 1 (the recipe's own: 2, README)
    assert not (tmp_path / "run" / "results.json").exists()


@pytest.mark.slow  # recipe subprocess runs
@pytest.mark.parametrize("backend", ["tensorboard", "mlflow"])
def test_the_optional_logger_backends_record_a_smoke_run(tmp_path, cache_root, backend, monkeypatch):
    from ddn_rl.training.logging import backend_available

    if not backend_available(backend):
        pytest.skip(f"{backend} is not installed (pip install -e '.[test]')")
    run_dir = tmp_path / "run"
    proc = run_recipe(run_dir, cache_root, f"logger={backend}")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    if backend == "tensorboard":
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        (events,) = run_dir.glob("tensorboard/*/events.out.tfevents.*")
        acc = EventAccumulator(str(events.parent), size_guidance={"images": 0, "scalars": 0}).Reload()
        assert [e.step for e in acc.Scalars("val/success_rate")] == [1] and len(acc.Images("val/accuracy_by_step")) == 1
        return
    import mlflow

    monkeypatch.setenv("MLFLOW_ALLOW_FILE_STORE", "true")  # what the recipe sets to write the store (docs/training.md, "Logging")
    client = mlflow.tracking.MlflowClient(tracking_uri=(run_dir / "mlruns").as_uri())
    (run,) = client.search_runs([client.get_experiment_by_name("ddn_rl").experiment_id])
    assert run.info.status == "FINISHED" and run.data.tags["group"] == f"{tmp_path.name}-run"  # the run is its own group
    assert run.data.params["model.name"] == "ddn" and "val/success_rate" in run.data.metrics
    artifacts = Path(run.info.artifact_uri.removeprefix("file://"))
    assert artifacts.is_relative_to(run_dir / "mlartifacts")
    assert (artifacts / "tables" / "val_example_plans" / "1.csv").read_text().startswith("window,task,video,start,goal,truth,plan")
    assert (artifacts / "images" / "val_accuracy_by_step" / "1" / "accuracy_by_step.png").stat().st_size > 0
