"""One run per directory: the lock file, stale locks, another run's files, the hydra callback, unique default dirs."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from recipe_modules import compose_recipe

from ddn_rl.training.rundir import LOCK_FILE, OWNER_FILE, RunDirError, acquire_lock, claim_run_dir

ROOT = Path(__file__).resolve().parents[1]
CONFIG = {"seed": 1, "batch_size": 64, "epochs": 2, "resume": None, "data": {"max_videos": 40, "cache_root": "/a"}}


def test_a_live_lock_refuses_and_a_dead_one_is_taken_over(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": sleeper.pid, "host": __import__("socket").gethostname(),
                                                      "started": 0, "token": "x"}))
        with pytest.raises(RunDirError, match=rf"in use by another run \(pid {sleeper.pid}") as err:
            claim_run_dir(tmp_path, CONFIG)
        assert "\n" not in str(err.value)
    finally:
        sleeper.kill()
        sleeper.wait()
    lock = claim_run_dir(tmp_path, CONFIG)  # its pid is dead now: a stale lock
    assert lock.owned and json.loads((tmp_path / LOCK_FILE).read_text())["pid"] == __import__("os").getpid()
    lock.release()
    assert not (tmp_path / LOCK_FILE).exists()
    # an empty lock file (a writer killed between create and write) is stale once it is old
    (tmp_path / LOCK_FILE).write_text("")
    import os

    os.utime(tmp_path / LOCK_FILE, (0, 0))
    acquire_lock(tmp_path).release()


def test_processes_started_together_get_one_owner(tmp_path):
    script = textwrap.dedent(f"""
        import importlib.util, sys, time
        sys.path.insert(0, {str(ROOT)!r})
        spec = importlib.util.spec_from_file_location("rundir", {str(ROOT / 'ddn_rl' / 'training' / 'rundir.py')!r})
        rundir = sys.modules["rundir"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(rundir)  # without ddn_rl.training (torch): every process is ready well before the start
        time.sleep(max(0.0, float(sys.argv[1]) - time.time()))
        try:
            lock = rundir.claim_run_dir({str(tmp_path / 'shared')!r}, {{"seed": int(sys.argv[2])}})
        except rundir.RunDirError:
            print("refused"); sys.exit(0)
        print("owner"); time.sleep(3.0); lock.release()
    """)
    import time

    start = time.time() + 4.0
    procs = [subprocess.Popen([sys.executable, "-c", script, str(start), str(i)], stdout=subprocess.PIPE, text=True)
             for i in range(6)]
    outs = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert sorted(outs) == ["owner"] + ["refused"] * 5, outs


def test_a_directory_with_another_runs_files_is_refused(tmp_path):
    claim_run_dir(tmp_path, CONFIG).release()
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "last.pt").write_bytes(b"x")
    with pytest.raises(RunDirError, match=r"holds another run's files \(checkpoints/last.pt\)"):
        claim_run_dir(tmp_path, CONFIG)  # a new run (no resume)
    with pytest.raises(RunDirError, match="holds another run's files"):
        claim_run_dir(tmp_path, CONFIG, resume=tmp_path.parent / "elsewhere" / "last.pt")  # resuming another run
    with pytest.raises(RunDirError, match=r"other settings: seed \(1 vs 0\)") as err:
        claim_run_dir(tmp_path, {**CONFIG, "seed": 0}, resume=tmp_path / "checkpoints" / "last.pt")
    assert "\n" not in str(err.value)
    with pytest.raises(RunDirError, match=r"batch_size \(64 vs 32\)"):
        claim_run_dir(tmp_path, {**CONFIG, "batch_size": 32}, resume=tmp_path / "checkpoints" / "last.pt")
    # the same run resumed, with more epochs and another cache root: accepted
    changed = {**CONFIG, "epochs": 5, "resume": str(tmp_path), "data": {"max_videos": 40, "cache_root": "/b"}}
    claim_run_dir(tmp_path, changed, resume=tmp_path / "checkpoints" / "last.pt").release()
    assert json.loads((tmp_path / OWNER_FILE).read_text())["identity"]["seed"] == 1


def run_train(*overrides, timeout=240):
    cmd = [sys.executable, str(ROOT / "recipes" / "train.py"), "data.max_videos=40", "epochs=1", "batch_size=64",
           "progress=false", "logger=none", "threads=1", *overrides]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.slow  # two recipe subprocess runs
def test_the_recipe_refuses_a_shared_directory_before_hydra_writes_into_it(tmp_path):
    run_dir, cache = tmp_path / "run", tmp_path / "cache"
    first = run_train(f"hydra.run.dir={run_dir}", f"data.cache_root={cache}", "seed=1")
    assert first.returncode == 0, first.stderr[-2000:]
    config_before = (run_dir / ".hydra" / "config.yaml").read_text()
    last_before = (run_dir / "checkpoints" / "last.pt").read_bytes()
    second = run_train(f"hydra.run.dir={run_dir}", f"data.cache_root={cache}", "seed=0")
    assert second.returncode == 2
    lines = [line for line in second.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "holds another run's files" in lines[0], second.stderr
    # nothing of the refused run: hydra's config still says seed 1, the checkpoints are untouched
    assert (run_dir / ".hydra" / "config.yaml").read_text() == config_before and "seed: 1" in config_before
    assert (run_dir / "checkpoints" / "last.pt").read_bytes() == last_before
    assert not (run_dir / LOCK_FILE).exists()
    resumed = run_train(f"hydra.run.dir={run_dir}", f"data.cache_root={cache}", "seed=0", f"resume={run_dir}")
    assert resumed.returncode == 2 and "seed (1 vs 0)" in resumed.stderr
    assert (run_dir / ".hydra" / "config.yaml").read_text() == config_before


def test_the_default_run_directory_is_unique_per_start():
    cfg = compose_recipe("train", return_hydra_config=True)
    assert re.search(r"_\d\d-\d\d-\d\d-\d{6}$", cfg.hydra.run.dir), cfg.hydra.run.dir  # microseconds in the stamp
    assert cfg.hydra.callbacks.run_dir._target_ == "ddn_rl.training.rundir.RunDirCallback"


def test_temporary_files_a_killed_run_left_are_removed_when_the_lock_is_taken(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    left = [tmp_path / "checkpoints" / ".last.pt.k3j2.tmp", tmp_path / ".results.json.a1b2.tmp"]
    for path in left:
        path.write_bytes(b"half")
    (tmp_path / LOCK_FILE).write_text(json.dumps({"pid": 2**22 + 12345, "host": __import__("socket").gethostname()}))
    claim_run_dir(tmp_path, CONFIG).release()  # a dead pid's lock: taken over, its temporary files removed
    assert not any(path.exists() for path in left)


RESULT_RECIPES = ["evaluate", "compare", "closed_loop", "variable_horizon", "sweep_horizon", "policy_in_latent_env"]


@pytest.mark.parametrize("recipe", RESULT_RECIPES)
def test_recipes_that_write_results_refuse_a_directory_holding_another_runs(recipe, tmp_path, capsys):
    """e.g. ``evaluate.py hydra.run.dir=<a training run>`` overwrote that run's .hydra/config.yaml (and so misread
    its data) and would have overwritten its results.json."""
    from ddn_rl.training.rundir import RunDirCallback
    from hydra.utils import instantiate

    run_dir = tmp_path / "train"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "results.json").write_text('{"val_metrics": {}}\n')
    cfg = compose_recipe(recipe, f"hydra.run.dir={run_dir}", return_hydra_config=True)
    callback = instantiate(cfg.hydra.callbacks.run_dir)
    assert isinstance(callback, RunDirCallback) and callback.resume_key is None
    with pytest.raises(SystemExit) as exit_:
        callback.on_run_start(cfg)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"error: {run_dir}: holds another run's files (results.json)" in err and "resume=" not in err
    assert sorted(p.name for p in run_dir.iterdir()) == ["checkpoints", "results.json"]  # no lock, no run.json left
    fresh = tmp_path / "fresh"  # a fresh directory is claimed, and released at the run's end
    cfg = compose_recipe(recipe, f"hydra.run.dir={fresh}", return_hydra_config=True)
    callback = instantiate(cfg.hydra.callbacks.run_dir)
    callback.on_run_start(cfg)
    assert (fresh / LOCK_FILE).is_file()
    callback.on_run_end(None)
    assert not (fresh / LOCK_FILE).exists()


@pytest.mark.parametrize("name, overrides", [
    ("evaluate", ["checkpoint=a.pt"]), ("compare", ["compare=smoke"]), ("closed_loop", ["closed_loop=smoke", "num_threads=null"]),
    ("variable_horizon", ["variable_horizon=smoke", "num_threads=null"]), ("sweep_horizon", []),
])
@pytest.mark.parametrize("held", ["results.json", "checkpoints/best.pt"])
def test_a_recipe_run_in_process_refuses_a_directory_holding_results(tmp_path, monkeypatch, name, overrides, held):
    """In-process runs and -m sweep jobs, which the hydra callback does not see, are refused in ``run()``."""
    from recipe_modules import loaded_recipe

    (tmp_path / held).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / held).write_text("an earlier run's")
    monkeypatch.chdir(tmp_path)
    with loaded_recipe(name) as module:
        cfg = compose_recipe(name, f"data.cache_root={tmp_path / 'cache'}", *overrides)
        with pytest.raises(RunDirError, match=rf"^{re.escape(str(tmp_path))}: holds another run's files \({re.escape(held)}\), which this run would overwrite"):
            module.run_comparison(cfg, tmp_path) if name == "compare" else module.run(cfg)
    assert (tmp_path / held).read_text() == "an earlier run's" and not (tmp_path / "cache").exists()
