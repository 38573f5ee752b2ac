"""Bad inputs end in one line naming the file / line / key (exit status 2 from the recipes), never a traceback.

Annotation, task and video-list files that are not UTF-8 or hold an over-long CSV field, an empty ``.npy``,
optimiser values of the wrong type, ``examples=-1``, an unknown ``optim.selection``, checkpoints that are
text or damaged or away from their run, every video without features, a resume with another batch size.
Values of the wrong type in ``optim.*`` and ``data.*`` are hydra's to refuse while it composes the config
(against their structured configs): its message names the override and the key (exit status 1).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from recipe_modules import compose_recipe, import_recipe

from ddn_rl.data.annotations import AnnotationError, load_crosstask
from ddn_rl.data.curation import CurationConfig
from ddn_rl.data.dataset import CrossTaskPlanning
from ddn_rl.data.features import FeatureError, MissingFeaturesError, NpyFeatureSource
from ddn_rl.data.toy import write_toy_release
from ddn_rl.training import resolve_optim
from ddn_rl.training.checkpoint import CheckpointError

ROOT = Path(__file__).resolve().parents[1]
TINY = ["data.max_videos=40", "progress=false"]


def one_line(err: BaseException) -> str:
    text = str(err)
    assert "\n" not in text, text
    return text


@pytest.fixture
def release(tmp_path):
    return write_toy_release(tmp_path / "release", num_tasks=2, videos_per_task=3, seed=0)


# ---- annotation, task and video-list files ---------------------------------------------------------------
def test_non_utf8_files_name_the_file_and_line(release):
    rel = release / "crosstask_release"
    annotation = sorted((rel / "annotations").glob("*.csv"))[0]
    (rel / "videos_val.csv").write_text("10001,toy00v000,https://example.org/a\n10001,toy00v001,https://example.org/b\n")
    for path in (rel / "tasks_primary.txt", rel / "videos_val.csv", annotation):
        original = path.read_bytes()
        lines = original.split(b"\n")
        lines[1] = lines[1] + b"\xe9t\xe9"  # Latin-1 "été" on line 2
        path.write_bytes(b"\n".join(lines))
        with pytest.raises(AnnotationError, match=rf"{path.name}:2: not UTF-8 text \(byte 0xe9") as err:
            load_crosstask(release)
        one_line(err.value)
        path.write_bytes(original)
    load_crosstask(release)


def test_over_long_csv_fields_name_the_file_and_line(release):
    rel = release / "crosstask_release"
    annotation = sorted((rel / "annotations").glob("*.csv"))[0]
    original = annotation.read_text()
    annotation.write_text(original + '1,"' + "9" * 131_073 + '",2\n')
    with pytest.raises(AnnotationError, match=rf"{annotation.name}:\d+: malformed annotation file: field larger than field limit"):
        load_crosstask(release)
    annotation.write_text(original)
    videos = rel / "videos_val.csv"
    videos.write_text('10001,toy00v000,https://example.org/a\n10001,"' + "x" * 200_000 + '",https://example.org/b\n')
    with pytest.raises(AnnotationError, match=r"videos_val.csv:2: malformed video list: field larger than field limit") as err:
        load_crosstask(release)
    one_line(err.value)


def test_an_unreadable_annotation_path_is_an_annotation_error(release):
    folder = release / "crosstask_release" / "annotations" / "10001_dir.csv"
    folder.mkdir()  # a folder where a file should be: IsADirectoryError before
    with pytest.raises(AnnotationError, match="10001_dir.csv: cannot read annotation file"):
        load_crosstask(release)


# ---- feature files ---------------------------------------------------------------------------------------
def test_an_empty_npy_file_is_a_feature_error(tmp_path):
    from ddn_rl.data.annotations import Segment, VideoAnnotation

    (tmp_path / "crosstask_features").mkdir()
    (tmp_path / "crosstask_features" / "abc.npy").write_bytes(b"")
    video = VideoAnnotation("1", "abc", (Segment(1, 0.0, 2.0),))
    with pytest.raises(FeatureError, match=r"abc.npy: not a readable .npy array: empty file \(0 bytes\)"):
        NpyFeatureSource(tmp_path).num_seconds(video)
    (tmp_path / "crosstask_features" / "abc.npy").write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': '<f4',   \n")
    with pytest.raises(FeatureError, match="not a readable .npy array"):
        NpyFeatureSource(tmp_path).num_seconds(video)


def test_every_video_without_features_says_so(release, tmp_path):
    (tmp_path / "features" / "crosstask_features").mkdir(parents=True)
    config = CurationConfig(annotations_root=str(release), split="random", vocabulary=133, features="real",
                            features_root=str(tmp_path / "features"), missing_features="skip")
    with pytest.raises(MissingFeaturesError, match="crosstask_features: no video had features: none of the 6 selected") as err:
        CrossTaskPlanning("train", horizon=3, config=config, root=tmp_path / "cache")
    assert "longer than any video" not in one_line(err.value)


# ---- optimiser values -------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "optim, key",
    [
        ({"betas": [0.5, "x"]}, "optim.betas"),
        ({"betas": [0.5, float("nan")]}, "optim.betas"),
        ({"scheduler": {"factor": "x"}}, "optim.scheduler.factor"),
        ({"scheduler": {"min_lr": float("inf")}}, "optim.scheduler.min_lr"),
        ({"lr": float("inf")}, "optim.lr"),
        ({"grad_clip": float("nan")}, "optim.grad_clip"),
        ({"name": ["adam"]}, "optim.name"),
        ({"scheduler": "plateau"}, "optim.scheduler"),
        ({"find_unused_parameters": "maybe"}, "optim.find_unused_parameters"),  # yes/no: booleans (OmegaConf)
    ],
)
def test_optimiser_values_of_the_wrong_type_name_the_key(optim, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")) as err:
        resolve_optim(optim)
    one_line(err.value)


# ---- the recipes ------------------------------------------------------------------------------------------
def load_recipe(name: str):
    return import_recipe(name)


def compose(config_name: str, *overrides: str):
    tiny = TINY if config_name == "train" else ["data.max_videos=40"]
    return compose_recipe(config_name, *tiny, "logger=none", *overrides)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny training run (subprocess: hydra writes its .hydra/config.yaml, which evaluation reads)."""
    base = tmp_path_factory.mktemp("trained")
    cmd = [sys.executable, str(ROOT / "recipes" / "train.py"), *TINY, "epochs=1", "batch_size=64", "logger=none",
           "threads=1", f"data.cache_root={base / 'cache'}", f"hydra.run.dir={base / 'run'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return base / "run", base / "cache"


@pytest.mark.parametrize(
    "override, key",
    [("optim.betas=[0.5,x]", "optim.betas[1]"), ("optim.scheduler.factor=x", "optim.scheduler.factor"),
     ("data.max_videos=abc", "data.max_videos")],
)
def test_hydra_refuses_values_of_the_wrong_type_while_composing(override, key):
    """configs/optim and configs/data extend their structured configs (optim/base, data/base): hydra's own
    error names the override, its cause the key."""
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match=re.escape(f"Error merging override {override}")) as err:
        compose("train", override)
    assert f"full_key: {key}" in str(err.value.__cause__)


#: what each recipe checks before any data are curated or any system trained: (recipe, its checking step)
CHECKS = {"train": lambda m, cfg: m.check_options(cfg), "evaluate": lambda m, cfg: m.check_options(cfg),
          "curate": lambda m, cfg: m.run(cfg), "compare": lambda m, cfg: m.comparison_plan(cfg),
          "closed_loop": lambda m, cfg: m.check_options(cfg), "variable_horizon": lambda m, cfg: m.check_options(cfg)}


@pytest.mark.parametrize(
    "recipe, overrides, match",
    [
        # a key hydra added because its own error said "use +epoch=3": it used to be ignored silently
        ("train", ["+epoch=3"], r"^epoch: unknown key of train\.yaml \(added with \+epoch=\?\); known keys are \[.*'epochs'"),
        ("evaluate", ["+chekpoint=a.pt"], r"^chekpoint: unknown key of evaluate\.yaml"),
        ("curate", ["+horizn=4"], r"^horizn: unknown key of curate\.yaml"),
        ("compare", ["compare=smoke", "+seedz=[1]"], r"^seedz: unknown key of compare\.yaml"),
        ("closed_loop", ["closed_loop=smoke", "+sytems=[ddn]"], r"^sytems: unknown key of closed_loop\.yaml"),
        ("variable_horizon", ["variable_horizon=smoke", "+t_mx=4"], r"^t_mx: unknown key of variable_horizon\.yaml"),
        # values of the wrong type for the YAML's default (were truthy strings, TypeErrors or int() tracebacks)
        ("curate", ["count_only=maybe"], r"^count_only: expected true or false, got 'maybe'"),
        ("curate", ["horizon=${nope}"], r"^horizon: Interpolation key 'nope' not found"),  # was OmegaConf's three-line message
        ("evaluate", ["walkthrough=maybe"], r"^walkthrough: expected true or false"),
        ("train", ["horizon=abc"], r"^horizon: expected an integer, got 'abc'"),
        ("compare", ["compare=smoke", "horizons=3"], r"^horizons: expected a list, got 3"),
        ("compare", ["compare=smoke", "horizons=[abc]"], r"^horizons: expected a list of integers >= 1, got \['abc'\]"),
        # out of range, refused before the work (were: after the data, after a job, or after planning)
        ("train", ["epochs=0"], r"^epochs: expected an integer >= 1, got 0"),
        ("evaluate", ["interval=bogus"], r"^interval: 'bogus' is not one of"),
        ("evaluate", ["miou_batch_size=0"], r"^miou_batch_size: must be null or an integer >= 1, got 0"),
        ("compare", ["compare=smoke", "confidence=2"], r"^confidence: must be a number in \(0, 1\), got 2"),
        ("compare", ["compare=smoke", "n_resamples=0"], r"^n_resamples: must be an integer >= 1, got 0"),
        ("compare", ["compare=smoke", "workers=0"], r"^workers: must be an integer >= 1"),
        ("closed_loop", ["closed_loop=smoke", "confidence=5"], r"^confidence: must be a number in \(0, 1\), got 5"),
        ("closed_loop", ["closed_loop=smoke", "eval_batch_size=0"], r"^eval_batch_size: must be an integer >= 1"),
        ("variable_horizon", ["variable_horizon=smoke", "stop_head.epochs=0"], r"^stop_head\.epochs: must be an integer >= 1, got 0"),
        ("variable_horizon", ["variable_horizon=smoke", "length_head.lr=-1"], r"^length_head\.lr: must be a finite number > 0"),
        # an unknown system names the key and the known systems (was: FileNotFoundError of a yaml path)
        ("compare", ["compare=smoke", "planning_systems=[random,dnn]"], r"^planning_systems: 'dnn' is not a system .*known: \[.*'ddn'"),
        ("closed_loop", ["closed_loop=smoke", "systems=[dnn]"], r"^systems: 'dnn' is not a system"),
        ("variable_horizon", ["variable_horizon=smoke", "systems=[dnn]"], r"^systems: 'dnn' is not a system"),
    ],
)
def test_recipes_refuse_unknown_keys_wrong_types_and_bad_values_before_any_work(recipe, overrides, match, tmp_path, monkeypatch):
    from recipe_modules import loaded_recipe

    monkeypatch.chdir(tmp_path)
    with loaded_recipe(recipe) as module:
        cfg = compose_recipe(recipe, f"data.cache_root={tmp_path / 'cache'}", *overrides)
        with pytest.raises(ValueError, match=match) as err:
            CHECKS[recipe](module, cfg)
    one_line(err.value)
    assert not (tmp_path / "cache").exists()  # refused before any data were curated


def test_every_recipe_config_passes_its_own_check():
    from ddn_rl.utils.recipe import check_recipe_config

    for name, presets in (("train", ["model=retrieval", "data=coin"]), ("evaluate", []), ("curate", []), ("compare", ["compare=quick"]),
                          ("closed_loop", ["closed_loop=quick"]), ("variable_horizon", ["variable_horizon=quick"]),
                          ("sweep_horizon", []), ("policy_in_latent_env", [])):
        for preset in [None, *presets]:
            check_recipe_config(compose_recipe(name, *([preset] if preset else [])), ROOT / "configs" / f"{name}.yaml")


@pytest.mark.slow  # needs the recipe-trained run (a subprocess)
@pytest.mark.parametrize(
    "overrides, match",
    [
        (["+optim.momentum=0.9"], r"optim\.momentum: unknown key"),  # hydra adds it (+); the library refuses it
        (["optim.lr=inf"], r"optim\.lr: must be a positive finite number, got inf"),
        (["optim.selection=bogus"], r"optim\.selection: \['bogus'\] not validation metric"),
        (["batch_size=0"], r"batch_size"),
    ],
)
def test_train_recipe_refuses_bad_optim_values_before_training(trained, tmp_path, monkeypatch, overrides, match):
    _, cache = trained
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=match) as err:
        load_recipe("train").run(compose("train", f"data.cache_root={cache}", "epochs=1", "batch_size=64", *overrides))
    one_line(err.value)
    assert not (tmp_path / "checkpoints").exists()


@pytest.mark.slow  # needs the recipe-trained run (a subprocess)
def test_resume_with_another_batch_size_is_refused(trained, tmp_path, monkeypatch):
    run_dir, cache = trained
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CheckpointError, match="batch_size 64.*resume with batch_size=64"):
        load_recipe("train").run(compose("train", f"data.cache_root={cache}", "epochs=2", "batch_size=32", f"resume={run_dir}"))
    assert not (tmp_path / "checkpoints" / "last.pt").exists()


def evaluate(trained, tmp_path, monkeypatch, *overrides):
    _, cache = trained
    out = tmp_path / "eval"
    out.mkdir(exist_ok=True)
    monkeypatch.chdir(out)
    return load_recipe("evaluate").run(compose("evaluate", f"data.cache_root={cache}", "bootstrap_resamples=20",
                                               "walkthrough=false", *overrides))


@pytest.mark.slow  # needs the recipe-trained run (a subprocess)
def test_evaluate_refuses_bad_values_and_bad_checkpoints_in_one_line(trained, tmp_path, monkeypatch):
    run_dir, _ = trained
    with pytest.raises(ValueError, match=r"examples: must be an integer >= 0, got -1"):
        evaluate(trained, tmp_path, monkeypatch, f"checkpoint={run_dir}", "examples=-1")
    text = tmp_path / "notes.pt"
    text.write_text("epoch 3\n")
    with pytest.raises(CheckpointError, match=r"notes\.pt: cannot be read") as err:
        evaluate(trained, tmp_path, monkeypatch, f"checkpoint={text}")
    one_line(err.value)
    # a copy of best.pt with one flipped byte in the middle of the file, kept inside a run layout
    damaged_run = tmp_path / "damaged"
    shutil.copytree(run_dir, damaged_run)
    best = damaged_run / "checkpoints" / "best.pt"
    from ddn_rl.training.checkpoint import load_checkpoint

    payload = load_checkpoint(best)
    needle = max(payload["model"].values(), key=lambda t: t.numel()).numpy().tobytes()[:256]
    data = bytearray(best.read_bytes())
    data[data.find(needle) + 100] ^= 0x01
    best.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="best.pt: checksum mismatch in its weights") as err:
        evaluate(trained, tmp_path, monkeypatch, f"checkpoint={best}")
    one_line(err.value)


@pytest.mark.slow  # needs the recipe-trained run (a subprocess)
def test_evaluate_refuses_a_checkpoint_away_from_its_run_unless_told(trained, tmp_path, monkeypatch):
    run_dir, _ = trained
    loose = tmp_path / "elsewhere" / "model.pt"
    loose.parent.mkdir()
    shutil.copy(run_dir / "checkpoints" / "best.pt", loose)
    with pytest.raises(ValueError, match=r"model\.pt: no training run config next to it .*data_from_run=false") as err:
        evaluate(trained, tmp_path, monkeypatch, f"checkpoint={loose}")
    one_line(err.value)
    assert not (tmp_path / "eval" / "results.json").exists()
    # told: this run's data.* options (the same as training's here) are used
    path = evaluate(trained, tmp_path, monkeypatch, f"checkpoint={loose}", "data_from_run=false")
    assert json.loads(Path(path).read_text())["planning"]["num_windows"] > 0


@pytest.mark.slow  # needs the recipe-trained run (a subprocess)
def test_evaluate_refuses_a_run_whose_config_is_another_runs(trained, tmp_path, monkeypatch):
    run_dir, _ = trained
    other = tmp_path / "other"
    shutil.copytree(run_dir, other)
    config = other / ".hydra" / "config.yaml"
    config.write_text(config.read_text().replace("seed: 0", "seed: 1"))
    with pytest.raises(ValueError, match=r"trained with seed 0 but its run's .*config.yaml says seed 1") as err:
        evaluate(trained, tmp_path, monkeypatch, f"checkpoint={other}")
    one_line(err.value)
    config.write_text(config.read_text().replace("seed: 1", "seed: 0").replace("max_videos: 40", "max_videos: 39"))
    with pytest.raises(ValueError, match=r"was trained on data .* but its run's config curates"):
        evaluate(trained, tmp_path, monkeypatch, f"checkpoint={other}")


@pytest.mark.slow  # recipe subprocess run
def test_curate_recipe_reports_bad_input_in_one_line(tmp_path):
    release = write_toy_release(tmp_path / "release", num_tasks=2, videos_per_task=3, seed=0)
    tasks = release / "crosstask_release" / "tasks_primary.txt"
    tasks.write_bytes(tasks.read_bytes().replace(b"\n", b"\xff\n", 1))
    cmd = [sys.executable, str(ROOT / "recipes" / "curate.py"), f"data.annotations_root={release}",
           f"data.cache_root={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / 'run'}", "progress=false"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT,
                          env={**os.environ, "HYDRA_FULL_ERROR": "1"})
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert lines == [f"error: {tasks}:1: not UTF-8 text (byte 0xff at offset {lines[0].split('offset ')[1].split(')')[0]}); "
                     "the task file must be UTF-8"], proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr + proc.stdout


@pytest.mark.slow  # needs the recipe-trained run (a subprocess)
def test_the_evaluate_wrapper_exits_2_with_one_line(trained, tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint\n")
    cmd = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), f"checkpoint={text}", "logger=none",
           f"hydra.run.dir={tmp_path / 'run'}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and "notes.pt: cannot be read" in lines[0], proc.stderr[-2000:]


@pytest.mark.slow  # needs the recipe-trained run (a subprocess) and an evaluate subprocess
def test_evaluate_into_a_training_run_directory_loses_none_of_its_files(trained, tmp_path):
    run_dir, cache = trained
    target = tmp_path / "run"
    shutil.copytree(run_dir, target)
    before = {p.relative_to(target): p.read_bytes() for p in target.rglob("*") if p.is_file()}
    cmd = [sys.executable, str(ROOT / "recipes" / "evaluate.py"), f"checkpoint={run_dir}", "logger=none", "walkthrough=false",
           "bootstrap_resamples=20", f"data.cache_root={cache}", f"hydra.run.dir={target}"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and lines == [f"error: {target}: holds another run's files (checkpoints/best.pt, checkpoints/last.pt, "
                                              "results.json), which this run would overwrite; pick another hydra.run.dir, or leave "
                                              "hydra.run.dir at its default (a fresh directory per run)"], proc.stderr[-2000:]
    # hydra's .hydra/config.yaml of the training run (what data_from_run reads) and its results.json are untouched
    assert {p.relative_to(target): p.read_bytes() for p in target.rglob("*") if p.is_file()} == before
