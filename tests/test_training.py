"""train_system: the epoch loop, model selection, checkpoints, resume after a kill, refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ddn_rl.systems import PlanningSystem, build_system, register_system
from ddn_rl.systems.base import SYSTEMS
from ddn_rl.training import resolve_optim, train_system
from ddn_rl.training.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    load_system,
    payload_checksums,
    save_checkpoint,
)
from ddn_rl.training.synthetic import SyntheticWindows

OBS, A, T = 10, 5, 3
SMALL = {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8, "planner": {"beam_width": 3}}
OPTIM = {"epochs": 4, "lr": 3e-3}


def make_run(name="ddn", seed=0, model=None, data_seed=0):
    torch.manual_seed(seed)
    system = build_system(name, OBS, A, T, config={**SMALL, **(model or {})})
    train = SyntheticWindows(num_windows=64, horizon=T, obs_dim=OBS, num_actions=A, batch_size=16, seed=data_seed)
    val = SyntheticWindows(num_windows=16, horizon=T, obs_dim=OBS, num_actions=A, seed=data_seed, split="val")
    return system, train, val


def weights(system):
    return {k: v.clone() for k, v in system.state_dict().items()}


def same_weights(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_trains_validates_and_checkpoints(tmp_path):
    system, train, val = make_run()
    result = train_system(system, train, val, OPTIM, tmp_path, progress=False)
    assert len(result.history) == 4 and [r["epoch"] for r in result.history] == [1, 2, 3, 4]
    rec = result.history[-1]
    for key in ("lr", "train/loss", "train/loss_world_model", "train/action_accuracy", "train/latent_std",
                "throughput/samples_per_s", "val/success_rate", "val/mean_accuracy", "val/loss"):
        assert key in rec, key
    assert result.history[-1]["train/loss"] < result.history[0]["train/loss"]
    assert result.last_checkpoint == tmp_path / "checkpoints" / "last.pt" and result.last_checkpoint.is_file()
    assert result.best_checkpoint.is_file()
    # best = the lexicographic max of (success_rate, mean_accuracy) over the validations
    scores = [(r["val/success_rate"], r["val/mean_accuracy"]) for r in result.history]
    assert result.best_epoch == 1 + scores.index(max(scores))
    assert result.val_metrics["success_rate"] == max(scores)[0]
    best = load_checkpoint(result.best_checkpoint)
    assert best["epoch"] + 1 == result.best_epoch
    payload = load_checkpoint(result.last_checkpoint)
    for key in ("model", "optimizer", "scheduler", "rng", "epoch", "system", "data_digest", "format_version"):
        assert key in payload
    assert payload["system"]["name"] == "ddn" and payload["system"]["horizon"] == T
    assert set(payload["rng"]["ranks"][0]) >= {"python", "numpy", "torch", "generator"}
    rebuilt = load_system(result.last_checkpoint)
    assert same_weights(weights(rebuilt), weights(system))


def _killed_run(run_dir: str, kill_after: int, epochs: int) -> None:
    """Run in a subprocess: train and SIGKILL this process right after epoch ``kill_after``'s checkpoint."""

    def kill(epoch, record):
        if epoch + 1 == kill_after:
            os.kill(os.getpid(), signal.SIGKILL)

    system, train, val = make_run()
    train_system(system, train, val, {**OPTIM, "epochs": epochs}, run_dir, progress=False, seed=3, on_epoch_end=kill)


@pytest.fixture
def one_thread():
    """Every process of a bit-identity comparison computes with the same thread count (here 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow  # two trainings, one in a killed subprocess
def test_killed_and_resumed_run_ends_with_the_same_weights(tmp_path, one_thread):
    straight, train, val = make_run()
    train_system(straight, train, val, OPTIM, tmp_path / "straight", progress=False, seed=3)

    killed = tmp_path / "killed"
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_training as t; "
            f"t._killed_run({str(killed)!r}, 2, {OPTIM['epochs']})")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # as the parent (one_thread)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert load_checkpoint(killed / "checkpoints" / "last.pt")["epoch"] == 1  # epochs 1 and 2 done

    resumed, train, val = make_run(seed=123)  # other initial weights: all state must come from the checkpoint
    result = train_system(resumed, train, val, OPTIM, tmp_path / "resumed", progress=False, seed=3,
                          resume=killed / "checkpoints" / "last.pt")
    assert [r["epoch"] for r in result.history] == [1, 2, 3, 4]
    assert same_weights(weights(resumed), weights(straight))


def test_resume_is_refused_for_another_model_config_or_dataset(tmp_path):
    system, train, val = make_run()
    result = train_system(system, train, val, {**OPTIM, "epochs": 1}, tmp_path, progress=False)
    last = result.last_checkpoint
    other, train2, val2 = make_run(model={"latent_dim": 16})
    with pytest.raises(CheckpointError, match=r"model\.latent_dim"):
        train_system(other, train2, val2, OPTIM, tmp_path / "b", resume=last, progress=False)
    other, train2, val2 = make_run(name="ddn_no_p")
    with pytest.raises(CheckpointError, match="name"):
        train_system(other, train2, val2, OPTIM, tmp_path / "c", resume=last, progress=False)
    other, train2, val2 = make_run(data_seed=1)
    with pytest.raises(CheckpointError, match="data digest"):
        train_system(other, train2, val2, OPTIM, tmp_path / "d", resume=last, progress=False)
    other, train2, val2 = make_run()
    with pytest.raises(CheckpointError, match=r"optim\.lr"):
        train_system(other, train2, val2, {**OPTIM, "lr": 1e-2}, tmp_path / "e", resume=last, progress=False)
    assert not (tmp_path / "b" / "checkpoints").exists()  # nothing written by a refused run


def test_bad_checkpoints_are_refused(tmp_path):
    system, _, _ = make_run()
    good = save_checkpoint(tmp_path / "good.pt", system, data_digest="x")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(truncated)
    junk = tmp_path / "junk.pt"
    torch.save({"weights": torch.zeros(2)}, junk)
    with pytest.raises(CheckpointError, match="not a ddn_rl"):
        load_checkpoint(junk)
    newer = load_checkpoint(good)
    newer["format_version"] = FORMAT_VERSION + 1
    torch.save(newer, tmp_path / "newer.pt")
    with pytest.raises(CheckpointError, match="newer"):
        load_system(tmp_path / "newer.pt")
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
    # weights_only: a pickle that would run code is refused, not executed
    evil = tmp_path / "evil.pt"
    torch.save({"kind": "ddn_rl.training.checkpoint", "hook": os.system}, evil)
    with pytest.raises(CheckpointError):
        load_checkpoint(evil)
    # a checkpoint whose weights do not fit its system
    broken = load_checkpoint(good)
    broken["model"].pop(next(k for k in broken["model"] if k.endswith(".weight")))
    broken["checksums"] = payload_checksums(broken)  # a consistent file, not a damaged one
    torch.save(broken, tmp_path / "broken.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_system(tmp_path / "broken.pt")


def test_optim_config_is_validated():
    assert resolve_optim(None)["lr"] == 1e-4 and resolve_optim(None)["scheduler"]["factor"] == 0.5
    for bad, key in (({"lr": -1}, "optim.lr"), ({"epochs": 1.5}, "optim.epochs"), ({"name": "sgd"}, "optim.name"),
                     ({"scheduler": {"patience": -1}}, "optim.scheduler.patience"),
                     ({"scheduler": {"factr": 0.1}}, "optim.scheduler"), ({"selection": []}, "optim.selection")):
        with pytest.raises(ValueError, match=key):
            resolve_optim(bad)
    system, train, val = make_run()
    with pytest.raises(ValueError, match="optim.selection"):
        train_system(system, train, val, {**OPTIM, "epochs": 1, "selection": ["succes_rate"]}, "/nonexistent/x", progress=False)


def test_scheduler_early_stopping_and_validation_interval(tmp_path):
    system, train, val = make_run()
    opt = {"epochs": 8, "lr": 1e-9, "val_every": 2, "early_stopping": 1, "scheduler": {"patience": 0},
           "selection": ["-loss"]}
    result = train_system(system, train, val, opt, tmp_path, progress=False)
    validated = [r for r in result.history if "val/loss" in r]
    assert [r["epoch"] for r in validated] == [r["epoch"] for r in result.history if r["epoch"] % 2 == 0]
    assert len(result.history) < 8  # stopped early: a 1e-9 learning rate cannot improve the loss
    lrs = [r["lr"] for r in result.history]
    assert lrs[-1] <= lrs[0]


def test_save_last_best_and_final_writes_fewer_checkpoints_and_selects_the_same(tmp_path, monkeypatch):
    """optim.save_last=best_and_final: last.pt only after a best epoch and the final one; the same selection and weights."""
    import ddn_rl.training.loop as loop

    opt = {**OPTIM, "lr": 1e-9, "epochs": 6, "val_every": 2, "selection": ["success_rate"]}  # a stalled selection
    written, real = {}, loop.save_checkpoint
    for mode in ("every_epoch", "best_and_final"):
        epochs = []
        monkeypatch.setattr(loop, "save_checkpoint", lambda path, *a, **k: (epochs.append(k["epoch"] + 1), real(path, *a, **k)))
        system, train, val = make_run()
        result = train_system(system, train, val, {**opt, "save_last": mode}, tmp_path / mode, progress=False)
        written[mode] = (epochs, result.best_epoch, weights(system), result.best_checkpoint, result.history)
    every, fewer = written["every_epoch"], written["best_and_final"]
    assert every[0] == [1, 2, 3, 4, 5, 6]
    improved, best = [], None  # the epochs whose validation became the best so far
    for record in every[4]:
        if "val/success_rate" in record and (best is None or record["val/success_rate"] > best):
            improved.append(record["epoch"])
            best = record["val/success_rate"]
    assert fewer[0] == sorted(set(improved) | {6}) and len(fewer[0]) < 6
    assert fewer[1] == every[1] == improved[-1]
    assert same_weights(every[2], fewer[2])
    assert load_checkpoint(fewer[3])["epoch"] + 1 == fewer[1]
    with pytest.raises(ValueError, match="optim.save_last"):
        resolve_optim({"save_last": "never"})


class ConstantPlanner(PlanningSystem):
    trainable = False

    def fit(self, dataset):
        counts = torch.zeros(self.num_actions)
        for batch in dataset.iter_windows(32):
            counts += torch.bincount(batch["action"].flatten(), minlength=self.num_actions)
        self.register_buffer("most_common", counts.argmax())

    def plan(self, td):
        td["plan"] = self.most_common.expand(td.shape[0], self.horizon).clone()
        return td


def test_non_trainable_systems_are_fitted_and_checkpointed(tmp_path):
    register_system("test_constant_planner")(ConstantPlanner)
    try:
        system = build_system("test_constant_planner", OBS, A, T)
        _, train, val = make_run()
        result = train_system(system, train, val, OPTIM, tmp_path, progress=False)
        assert "success_rate" in result.val_metrics and len(result.history) == 1
        assert load_checkpoint(result.best_checkpoint)["model"]["most_common"] == system.most_common
    finally:
        SYSTEMS.pop("test_constant_planner", None)


def test_resume_is_exact_on_the_curated_dataset_and_its_window_sampler(tmp_path, one_thread):
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.data.toy import write_toy_release

    release = write_toy_release(tmp_path / "release", num_tasks=2, videos_per_task=6, seed=0)
    config = CurationConfig(annotations_root=str(release), split="random", vocabulary=133, val_fraction=0.2)

    def run(run_dir, epochs, resume=None, init_seed=0):
        train = CrossTaskPlanning("train", horizon=T, config=config, root=tmp_path / "cache", batch_size=4, seed=5)
        val = CrossTaskPlanning("val", horizon=T, config=config, root=tmp_path / "cache", batch_size=8)
        torch.manual_seed(init_seed)
        system = build_system("ddn", train.obs_dim, train.num_actions, T, config=SMALL)
        train_system(system, train, val, {"epochs": epochs, "lr": 1e-3}, run_dir, progress=False, seed=2, resume=resume)
        return weights(system), train

    straight, train = run(tmp_path / "a", 3)
    assert train.num_windows > 8  # several batches per epoch: the sampler is mid-permutation across steps
    run(tmp_path / "b", 1)
    resumed, _ = run(tmp_path / "c", 3, resume=tmp_path / "b" / "checkpoints" / "last.pt", init_seed=9)
    assert same_weights(straight, resumed)


def test_validation_queries_carry_the_start_frames_like_evaluation():
    # a system that plans from the start's frames must see them in training-time validation too
    from tensordict import TensorDict

    from ddn_rl.evaluation.evaluate import collect_plans
    from ddn_rl.training.loop import evaluate_windows

    class Windows:
        def iter_windows(self, batch_size, shard=None):
            yield TensorDict(
                {"observation": torch.zeros(4, 2, 3), "goal_observation": torch.zeros(4, 2, 3),
                 "observation_frames": torch.ones(4, 2, 5, 3), "action": torch.zeros(4, 2, dtype=torch.long),
                 "window": torch.arange(4)[:, None].expand(4, 2), "task": torch.zeros(4, 2, dtype=torch.long)},
                [4, 2],
            )

    class FramesPlanner(torch.nn.Module):
        trainable, horizon, device = False, 2, torch.device("cpu")
        seen = []

        def plan(self, td):
            self.seen.append(tuple(td["observation_frames"].shape))
            td["plan"] = torch.zeros(td.shape[0], 2, dtype=torch.long)
            return td

    system = FramesPlanner()
    evaluate_windows(system, Windows(), with_loss=False)
    collect_plans(system, Windows())
    assert system.seen == [(4, 5, 3), (4, 5, 3)]


def test_validation_is_the_evaluation_pass(monkeypatch):
    # one evaluation path: the training loop's validation plans the windows with evaluation.collect_plans
    import ddn_rl.evaluation.evaluate as evaluation
    from ddn_rl.metrics import planning_metrics
    from ddn_rl.systems import build_system
    from ddn_rl.training.loop import evaluate_windows
    from ddn_rl.training.synthetic import SyntheticWindows

    data = SyntheticWindows(num_windows=20, horizon=2, obs_dim=6, num_actions=4, split="val", batch_size=8)
    torch.manual_seed(0)
    system = build_system("ddn", obs_dim=6, num_actions=4, horizon=2, config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8})
    calls = []
    original = evaluation.collect_plans
    monkeypatch.setattr(evaluation, "collect_plans", lambda *a, **k: calls.append(k) or original(*a, **k))
    metrics = evaluate_windows(system, data, batch_size=8)
    assert len(calls) == 1 and calls[0]["on_batch"] is not None  # the loss is added up in the same pass
    outcome = original(system, data, batch_size=8)
    assert {k: metrics[k] for k in planning_metrics(outcome.pred, outcome.gt)} == planning_metrics(outcome.pred, outcome.gt)
    assert metrics["windows"] == 20 and metrics["loss"] > 0 and system.training
