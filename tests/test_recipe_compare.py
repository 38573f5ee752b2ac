"""recipes/compare.py end to end with its smoke settings: every system trained, both tables written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_modules import compose_recipe, import_recipe

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "compare.py"
PLANNERS = ["random", "retrieval", "wltdo", "uaaa", "upn", "diffusion", "ddn_no_p", "ddn_no_t", "ddn_paper", "ddn"]
WALKERS = ["random", "retrieval", "visual_ordering", "causal_infogan", "ddn_no_t", "ddn_no_p", "ddn_paper", "ddn"]


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory, cache_root):
    run_dir = tmp_path_factory.mktemp("compare") / "run"
    # logger.backend=csv: a value override applies after the smoke preset (whose logger.backend is none)
    cmd = [sys.executable, str(RECIPE), "compare=smoke", f"data.cache_root={cache_root}", f"hydra.run.dir={run_dir}", "logger.backend=csv"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return run_dir, proc


@pytest.mark.slow  # recipe subprocess runs
def test_smoke_comparison_writes_both_tables(smoke_run):
    run_dir, proc = smoke_run
    text = (run_dir / "tables.md").read_text()
    assert "standin" in text and "NOT the real CrossTask features" in text
    table1 = text.split("## Table 1")[1].split("## Table 2")[0]
    table2 = text.split("## Table 2")[1]
    for label in ("Random", "Retrieval-Based", "WLTDO", "UAAA", "UPN", "DDN w/o P", "DDN w/o T", "| DDN |", "DDN (paper's score)"):
        assert label in table1, label
    for label in ("Random", "Retrieval-Based", "Visual Ordering", "Causal InfoGAN", "DDN w/o T", "DDN w/o P", "| DDN |", "DDN (paper's score)"):
        assert label in table2, label
    assert "Visual Ordering" not in table1 and "WLTDO" not in table2
    assert "T=3 SR" in table1 and "T=3 Hamming" in table2
    assert "interval over training seeds and test videos" in text and "- Protocol: split" in text
    assert "## Table 3: probabilistic plans" in text and "recomputed on each resample of test videos" in text
    assert "wrote" in proc.stdout
    # the logger (CSV here) gets each table as a table and its bar plot; the plots are also in the run dir
    for name, labels in (("table1_planning", PLANNERS), ("table2_walkthrough", WALKERS), ("table3_uncertainty", ["ddn"])):
        (table,) = run_dir.glob(f"csv/*/tables/{name}/final.csv")
        rows = table.read_text().splitlines()
        assert rows[0].startswith("system,T,") and len(rows) - 1 >= len(labels) and ",3," in rows[1]
        assert list(run_dir.glob(f"csv/*/images/{name}_plot/final.png")) and (run_dir / f"{name}.png").stat().st_size > 0
    assert "| DDN |" in text and any(r.startswith("DDN,3,") for r in next(run_dir.glob("csv/*/tables/table1_planning/final.csv")).read_text().splitlines())


@pytest.mark.slow  # recipe subprocess runs
def test_smoke_results_json_has_every_run_and_number(smoke_run):
    run_dir, _ = smoke_run
    results = json.loads((run_dir / "results.json").read_text())
    assert results["seeds"] == [0] and results["horizons"] == [3]
    runs = {r["system"]: r for r in results["runs"]}
    assert set(runs) == set(PLANNERS) | set(WALKERS)
    for name in PLANNERS:
        m = runs[name]["planning"]["metrics"]
        assert 0.0 <= m["success_rate"] <= m["mean_accuracy"] <= 1.0  # a fully right plan has every step right
        assert set(runs[name]["planning"]["intervals"]) >= {"success_rate", "mean_accuracy", "miou"}
    for name in WALKERS:
        w = runs[name]["walkthrough"]["metrics"]
        assert 0.0 <= w["pairwise_accuracy"] <= 1.0 and w["hamming_distance"] >= 0.0
    assert "walkthrough" not in runs["wltdo"] and "planning" not in runs["visual_ordering"]
    # the same test windows for every system, and UAAA read its frames from a copy of the same windows
    sizes = {r["planning"]["num_windows"] for r in results["runs"] if "planning" in r}
    assert len(sizes) == 1
    assert "uaaa" in results["data"]["3"]["variants"]
    table = results["tables"]["planning"]["3"]
    assert set(table) == set(PLANNERS)
    mean, low, high = table["ddn"]["success_rate"]
    # one seed: the interval is the test-sampling error alone (bootstrap over videos), not missing
    assert mean == pytest.approx(runs["ddn"]["planning"]["metrics"]["success_rate"]) and low <= mean <= high
    assert results["evaluation"]["interval"]["method"] == "seeds+videos"
    assert results["evaluation"]["protocol"]["split"].startswith("pdpp")
    assert "per_window" not in runs["ddn"]["planning"] and runs["ddn"]["planning"]["interval"]["method"] == "videos"
    assert {"mode_precision", "mode_recall", "kl", "nll"} <= set(runs["ddn"]["uncertainty"]["metrics"])
    table3 = results["tables"]["uncertainty"]["3"]
    assert {"ddn", "retrieval", "random"} <= set(table3) and "wltdo" not in table3  # systems with K plans only
    assert runs["retrieval"]["uncertainty"]["weights"] == "system"  # its K nearest windows' plans, 1/K each
    mean, low, high = table3["ddn"]["kl"]
    assert low <= mean <= high and runs["ddn"]["uncertainty"]["interval"]["method"] == "videos/recomputed"
    assert results["data"]["3"]["feature_source"] == "standin"
    assert results["model_configs"]["wltdo"]["latent_dim"] == 16  # the smoke overrides, read once at the start
    assert set(results["model_configs"]) == set(PLANNERS) | set(WALKERS)
    assert not list(run_dir.glob("runs/**/checkpoints/*.pt"))  # keep_checkpoints=false


@pytest.mark.slow  # recipe subprocess runs
def test_workers_give_the_same_tables_as_one_process(smoke_run, cache_root, tmp_path):
    """The smoke run (workers=2, the default) against workers=1: the same tables and per-run numbers."""
    run_dir, _ = smoke_run
    one = tmp_path / "one"
    cmd = [sys.executable, str(RECIPE), "compare=smoke", f"data.cache_root={cache_root}", f"hydra.run.dir={one}", "logger=none", "workers=1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    parallel, sequential = (json.loads((d / "results.json").read_text()) for d in (run_dir, one))
    assert parallel["machine"]["workers"] == 2 and sequential["machine"]["workers"] == 1
    assert parallel["tables"] == sequential["tables"] and parallel["markdown"] == sequential["markdown"]
    timing = ("train_s", "eval_s")
    assert [{k: v for k, v in r.items() if k not in timing} for r in parallel["runs"]] == \
           [{k: v for k, v in r.items() if k not in timing} for r in sequential["runs"]]
    assert "leaked" not in proc.stderr


@pytest.fixture(scope="module")
def recipe():
    return import_recipe("compare")


def compose(*overrides: str):
    return compose_recipe("compare", *overrides)


def test_presets_compose():
    full = compose()
    assert full.seeds == [0, 1, 2] and full.horizons == [3, 4] and full.logger.backend == "wandb" and full.logger.mode == "offline"
    assert full.planning_systems == PLANNERS and full.walkthrough_systems == WALKERS
    quick = compose("compare=quick")
    assert len(quick.seeds) >= 3 and quick.optim.epochs < full.optim.epochs and quick.data.video_fraction < 1.0


def test_per_system_overrides_compose_as_documented(recipe):
    """``model_overrides={ddn: {...}}`` / ``optim_overrides={...}`` on the command line, and ``+model_overrides.<system>``
    on top of a preset's own, reach the system's model and optimisation configs."""
    cfg = compose("model_overrides={ddn: {prior_hidden: 64}}", "optim_overrides={diffusion: {val_every: 20}}")
    assert recipe.model_config(cfg, "ddn", 0)["prior_hidden"] == 64
    assert recipe.optim_config(cfg, "diffusion")["val_every"] == 20 and recipe.optim_config(cfg, "ddn")["val_every"] == cfg.optim.val_every
    quick = compose("compare=quick", "+model_overrides.ddn.prior_hidden=64")
    assert recipe.model_config(quick, "ddn", 0)["prior_hidden"] == 64 and recipe.model_config(quick, "diffusion", 0)["hidden_dim"] == 32
    with pytest.raises(ValueError, match="model_overrides: expected a mapping"):
        recipe.model_config(compose("model_overrides=3"), "ddn", 0)


def test_a_system_in_the_wrong_table_is_refused(recipe, cache_root, tmp_path):
    cfg = compose("compare=smoke", f"data.cache_root={cache_root}", "planning_systems=[]", "walkthrough_systems=[wltdo]")
    with pytest.raises(ValueError, match="walkthrough_systems: 'wltdo'"):
        recipe.run_comparison(cfg, tmp_path / "bad")
    cfg = compose("compare=smoke", f"data.cache_root={cache_root}", "planning_systems=[visual_ordering]", "walkthrough_systems=[]")
    with pytest.raises(ValueError, match="planning_systems: 'visual_ordering'"):
        recipe.run_comparison(cfg, tmp_path / "bad2")
    with pytest.raises(FileNotFoundError, match="no_such_system"):
        recipe.model_config(cfg, "no_such_system", 0)
    for bad in ("0", "two"):
        with pytest.raises(ValueError, match="workers: must be an integer >= 1 or null"):
            recipe.worker_count(compose("compare=smoke", f"workers={bad}"), 12)
    assert recipe.worker_count(compose("compare=smoke", "workers=8"), 3) == 3  # never more than the jobs
    assert recipe.worker_count(compose("compare=smoke", "workers=null"), 100) >= 1


@pytest.mark.slow  # recipe subprocess runs
def test_reuse_runs_evaluates_kept_checkpoints_instead_of_retraining(tmp_path, cache_root):
    """reuse_runs=[dir]: the (T, seed, system) checkpoints kept by an earlier run are planned again, not retrained."""
    first, second = tmp_path / "first", tmp_path / "second"
    base = [sys.executable, str(RECIPE), "compare=smoke", f"data.cache_root={cache_root}", "logger=none",
            "planning_systems=[retrieval,ddn]", "walkthrough_systems=[]"]
    proc = subprocess.run(base + ["keep_checkpoints=true", f"hydra.run.dir={first}"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (first / "runs" / "T3" / "seed0" / "ddn" / "checkpoints" / "best.pt").is_file()
    proc = subprocess.run(base + [f"reuse_runs=[{first}]", f"hydra.run.dir={second}"], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    runs = {r["system"]: r for r in json.loads((first / "results.json").read_text())["runs"]}
    again = {r["system"]: r for r in json.loads((second / "results.json").read_text())["runs"]}
    for name in ("retrieval", "ddn"):
        assert again[name]["reused_checkpoint"].endswith(f"seed0/{name}/checkpoints/best.pt")
        assert again[name]["planning"]["metrics"] == runs[name]["planning"]["metrics"]
    assert not (second / "runs" / "T3" / "seed0" / "ddn" / "checkpoints").exists()  # nothing trained


@pytest.mark.slow  # recipe subprocess runs
def test_a_seed_invariant_system_runs_once_per_horizon_for_every_seed(tmp_path, cache_root):
    """Retrieval (``seed_invariant``) runs for the first seed only; its record for seed 1 is what a run of seed 1 gives."""
    base = [sys.executable, str(RECIPE), "compare=smoke", f"data.cache_root={cache_root}", "logger=none",
            "planning_systems=[random,retrieval]", "walkthrough_systems=[retrieval]"]
    both, alone = tmp_path / "both", tmp_path / "alone"
    for seeds, run_dir in (("[0,1]", both), ("[1]", alone)):
        proc = subprocess.run(base + [f"seeds={seeds}", f"hydra.run.dir={run_dir}"], capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    runs = {(r["system"], r["seed"]): r for r in json.loads((both / "results.json").read_text())["runs"]}
    assert [key for key in runs] == [("random", 0), ("retrieval", 0), ("random", 1), ("retrieval", 1)]  # the jobs' order
    copied, run_alone = runs["retrieval", 1], json.loads((alone / "results.json").read_text())["runs"][1]
    assert copied["same_as_seed"] == 0 and "same_as_seed" not in runs["retrieval", 0] and "same_as_seed" not in runs["random", 1]
    assert run_alone["system"] == "retrieval" and run_alone["seed"] == 1 and "same_as_seed" not in run_alone
    for table in ("planning", "walkthrough", "uncertainty"):
        assert copied[table] == run_alone[table] == runs["retrieval", 0][table]
    assert runs["random", 0]["planning"] != runs["random", 1]["planning"]  # a seeded system still runs per seed
    assert not list((both / "runs").glob("T3/seed1/retrieval"))  # no second job
