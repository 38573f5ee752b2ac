"""Checkpoint integrity: checksums of weights and state, the best epoch after a kill, resume refusals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ddn_rl.systems import build_system
from ddn_rl.training import train_system
from ddn_rl.training.checkpoint import (
    CheckpointError,
    check_best,
    held_epoch,
    load_checkpoint,
    load_system,
    payload_checksums,
    recorded_best,
    save_checkpoint,
)
from ddn_rl.training.synthetic import SyntheticWindows

OBS, A, T = 10, 5, 3
SMALL = {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8, "planner": {"beam_width": 3}}
OPTIM = {"epochs": 6, "lr": 3e-3, "selection": ["-loss"]}


def make_run(seed=0, batch_size=16):
    torch.manual_seed(seed)
    system = build_system("ddn", OBS, A, T, config=SMALL)
    train = SyntheticWindows(num_windows=64, horizon=T, obs_dim=OBS, num_actions=A, batch_size=batch_size, seed=0)
    val = SyntheticWindows(num_windows=16, horizon=T, obs_dim=OBS, num_actions=A, seed=0, split="val")
    return system, train, val


def flip_byte_of(path: Path, needle: bytes) -> None:
    """Flip one byte inside the stored bytes ``needle`` (e.g. a tensor's data) of ``path``."""
    data = bytearray(path.read_bytes())
    at = data.find(needle)
    assert at >= 0 and data.find(needle, at + 1) < 0, "the bytes to damage must occur once"
    data[at + len(needle) // 2] ^= 0x10
    path.write_bytes(bytes(data))


def test_checkpoints_record_epoch_and_checksums(tmp_path):
    system, train, val = make_run()
    result = train_system(system, train, val, {**OPTIM, "epochs": 2}, tmp_path, progress=False)
    last = load_checkpoint(result.last_checkpoint)
    assert last["format_version"] == 2 and last["epoch"] == 1 and held_epoch(last) == 2
    assert last["checksums"] == payload_checksums(last)
    assert last["extra"]["global_batch"] == 16 and last["extra"]["seed"] == 0
    best = check_best(result.best_checkpoint)
    assert held_epoch(best) == result.best_epoch == recorded_best(last)


def test_flipped_bytes_in_weights_or_state_are_refused(tmp_path):
    system, train, val = make_run()
    result = train_system(system, train, val, {**OPTIM, "epochs": 1}, tmp_path, progress=False)
    payload = load_checkpoint(result.last_checkpoint)
    biggest = max(payload["model"].values(), key=lambda t: t.numel())
    weights = tmp_path / "weights.pt"
    weights.write_bytes(result.last_checkpoint.read_bytes())
    flip_byte_of(weights, biggest.numpy().tobytes()[:256])
    with pytest.raises(CheckpointError, match=r"weights\.pt: checksum mismatch in its weights") as err:
        load_checkpoint(weights)
    assert "\n" not in str(err.value)
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_system(weights)  # evaluation's load
    # the optimiser's moments are part of the training state
    moment = max((v for s in payload["optimizer"]["state"].values() for v in s.values() if v.numel() > 64),
                 key=lambda t: t.numel())
    state = tmp_path / "state.pt"
    state.write_bytes(result.last_checkpoint.read_bytes())
    flip_byte_of(state, moment.numpy().tobytes()[:256])
    with pytest.raises(CheckpointError, match="checksum mismatch in its training state"):
        load_checkpoint(state)
    # a format-2 file whose checksums were removed is refused too; a format-1 file (none) still loads
    stripped = dict(payload)
    stripped.pop("checksums")
    torch.save(stripped, tmp_path / "stripped.pt")
    with pytest.raises(CheckpointError, match="no checksums"):
        load_checkpoint(tmp_path / "stripped.pt")
    stripped["format_version"] = 1
    torch.save(stripped, tmp_path / "v1.pt")
    assert load_checkpoint(tmp_path / "v1.pt")["epoch"] == 0


def test_text_and_malformed_files_named_pt_are_refused_in_one_line(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("epoch 3 was the best\n")  # torch's legacy unpickler: KeyError: 101 ('e')
    with pytest.raises(CheckpointError, match=r"notes\.pt: cannot be read") as err:
        load_checkpoint(text)
    assert "\n" not in str(err.value)
    system, _, _ = make_run()
    good = load_checkpoint(save_checkpoint(tmp_path / "good.pt", system))
    for field, value, match in (("model", [1, 2], "named tensors"), ("system", "ddn", "system"),
                                ("epoch", "3", "epoch"), ("extra", [], "extra")):
        bad = {**good, field: value}
        bad["checksums"] = payload_checksums(bad)
        torch.save(bad, tmp_path / "bad.pt")
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(tmp_path / "bad.pt")


def _kill_while_copying_best(run_dir: str) -> None:
    """Run in a subprocess: train, and SIGKILL this process in the middle of the second copy to best.pt."""
    import ddn_rl.training.resume as resume

    real, calls = resume.atomic_copy, []

    def copy(src, dst):
        calls.append(dst)
        if len(calls) == 2:  # a new best at a later epoch: last.pt already records it
            (dst.parent / f".{dst.name}.partial.tmp").write_bytes(src.read_bytes()[:4096])
            os.kill(os.getpid(), signal.SIGKILL)
        real(src, dst)

    resume.atomic_copy = copy
    system, train, val = make_run()
    train_system(system, train, val, OPTIM, run_dir, progress=False, seed=3)


@pytest.mark.slow  # a training in a killed subprocess
def test_a_kill_while_copying_the_best_is_detected_and_repaired_on_resume(tmp_path):
    run_dir = tmp_path / "run"
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_checkpoint_integrity as t; "
            f"t._kill_while_copying_best({str(run_dir)!r})")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    best_path, last_path = run_dir / "checkpoints" / "best.pt", run_dir / "checkpoints" / "last.pt"
    last = load_checkpoint(last_path)
    assert recorded_best(last) == held_epoch(last) != held_epoch(load_checkpoint(best_path))
    # evaluation refuses the stale best.pt in one line, naming the file that holds the recorded epoch
    with pytest.raises(CheckpointError, match=rf"holds epoch \d+ but .*last\.pt records best epoch {held_epoch(last)}") as err:
        check_best(best_path)
    assert "\n" not in str(err.value)
    # resume repairs it before training on
    system, train, val = make_run(seed=9)
    result = train_system(system, train, val, OPTIM, run_dir, progress=False, seed=3, resume=last_path)
    assert [r["epoch"] for r in result.history] == list(range(1, OPTIM["epochs"] + 1))
    assert held_epoch(check_best(best_path)) == result.best_epoch


def test_resume_refuses_a_best_record_no_file_holds(tmp_path):
    system, train, val = make_run()
    result = train_system(system, train, val, {**OPTIM, "epochs": 2}, tmp_path / "a", progress=False)
    last = load_checkpoint(result.last_checkpoint)
    last["extra"]["best"]["epoch"] = 1 if recorded_best(last) == 2 else 2
    last["extra"]["best"]["path"] = str(tmp_path / "a" / "checkpoints" / "best.pt")
    if held_epoch(load_checkpoint(result.best_checkpoint)) == last["extra"]["best"]["epoch"]:
        result.best_checkpoint.unlink()  # the record points at an epoch no file holds
    last["checksums"] = payload_checksums(last)
    torch.save(last, tmp_path / "forged.pt")
    system, train, val = make_run()
    with pytest.raises(CheckpointError, match="records best epoch .* but no file holds it") as err:
        train_system(system, train, val, {**OPTIM, "epochs": 3}, tmp_path / "b", progress=False, resume=tmp_path / "forged.pt")
    assert "\n" not in str(err.value)


def test_resume_with_another_batch_size_is_refused(tmp_path):
    system, train, val = make_run(batch_size=16)
    result = train_system(system, train, val, {**OPTIM, "epochs": 1}, tmp_path / "a", progress=False)
    system, train, val = make_run(batch_size=8)
    with pytest.raises(CheckpointError, match="batch_size 16.*resume with batch_size=16"):
        train_system(system, train, val, {**OPTIM, "epochs": 2}, tmp_path / "b", progress=False, resume=result.last_checkpoint)
    assert not (tmp_path / "b" / "checkpoints" / "last.pt").exists()


def test_selection_is_checked_before_the_first_epoch(tmp_path):
    system, train, val = make_run()
    with pytest.raises(ValueError, match=r"optim.selection: \['bogus'\] not validation metric"):
        train_system(system, train, val, {**OPTIM, "selection": ["bogus"]}, tmp_path / "a", progress=False)
    assert not (tmp_path / "a" / "checkpoints").exists()
    # a loss entry or diagnostic is a validation metric too (found on one batch, random state untouched)
    from ddn_rl.training.loop import validation_metric_names

    rng = torch.get_rng_state()
    assert "loss_world_model" in validation_metric_names(system, val)
    assert torch.equal(rng, torch.get_rng_state())
    result = train_system(system, train, val, {**OPTIM, "epochs": 1, "selection": ["-loss_world_model"]}, tmp_path / "b",
                          progress=False)
    assert result.best_epoch == 1


def test_a_run_whose_last_checkpoint_is_damaged_resumes_from_its_best_and_ends_the_same(tmp_path, caplog):
    from ddn_rl.training.resume import resume_checkpoint

    optim = {**OPTIM, "epochs": 4, "selection": ["loss"]}  # the highest loss: an early epoch is the best
    system, train, val = make_run()
    reference = train_system(system, train, val, optim, tmp_path / "ref", progress=False, seed=3)
    system, train, val = make_run()
    run = train_system(system, train, val, optim, tmp_path / "run", progress=False, seed=3)
    folder = tmp_path / "run" / "checkpoints"
    assert resume_checkpoint(folder) == folder / "last.pt"  # an intact last.pt is the one
    assert run.best_epoch < 4
    data = (folder / "last.pt").read_bytes()
    (folder / "last.pt").write_bytes(data[: len(data) // 2])  # e.g. a torn copy of the run directory
    picked = resume_checkpoint(folder)
    assert picked == folder / "best.pt" and f"resuming from {picked} (epoch {run.best_epoch})" in caplog.text
    system, train, val = make_run(seed=9)
    resumed = train_system(system, train, val, optim, tmp_path / "run", progress=False, seed=3, resume=picked)
    assert [r["epoch"] for r in resumed.history] == [1, 2, 3, 4] and resumed.best_epoch == reference.best_epoch
    for a, b in zip(load_checkpoint(reference.last_checkpoint)["model"].values(), load_checkpoint(folder / "last.pt")["model"].values()):
        assert torch.equal(a, b)
    (folder / "best.pt").write_bytes(b"")  # neither loads: last.pt, whose load names what is wrong with it
    (folder / "last.pt").write_bytes(b"junk")
    assert resume_checkpoint(folder) == folder / "last.pt"
