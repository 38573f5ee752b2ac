"""DistributedDataParallel: 2 CPU processes under torchrun (gloo) end with identical weights, and log the
global batch's training losses (the ranks' means all-reduced), what one process logs on the same windows."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

OBS, A, T = 10, 5, 3
pytestmark = pytest.mark.slow  # two torch.distributed ranks (subprocesses)


def _worker(out_dir: str) -> None:
    """What each torchrun process runs: sharded training of a tiny DDN for a few steps."""
    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system
    from ddn_rl.training.distributed import current_context, init_distributed, shutdown_distributed
    from ddn_rl.training.synthetic import SyntheticWindows

    ctx = init_distributed("cpu")
    assert ctx.world_size == 2
    torch.manual_seed(100 + ctx.rank)  # different initial weights per rank: DDP must broadcast rank 0's
    system = build_system("ddn", OBS, A, T, config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8,
                                                    "planner": {"beam_width": 3}})
    train = SyntheticWindows(num_windows=48, horizon=T, obs_dim=OBS, num_actions=A, batch_size=8)
    val = SyntheticWindows(num_windows=12, horizon=T, obs_dim=OBS, num_actions=A, split="val")
    seen = []
    sample = train.sample
    train.sample = lambda *a, **k: seen.append(sample(*a, **k)) or seen[-1]
    result = train_system(system, train, val, {"epochs": 2, "lr": 1e-2}, out_dir, progress=False, seed=0)
    torch.save({"weights": system.state_dict(), "first_batch": seen[0]["window"][:, 0].clone(),
                "val": result.val_metrics, "steps": len(seen), "world": current_context().world_size},
               Path(out_dir) / f"rank{ctx.rank}.pt")
    # the same processes, a second run: fixed even shards of one global batch (see the last test)
    torch.save({"history": _global_batch_losses(Path(out_dir) / "fixed", ctx.rank, ctx.world_size)}, Path(out_dir) / f"history{ctx.rank}.pt")
    shutdown_distributed()


@pytest.fixture(scope="module")
def two_ranks(tmp_path_factory) -> Path:
    """One torchrun of :func:`_worker` (2 processes) for every test here."""
    out = tmp_path_factory.mktemp("ddp")
    script = out / "worker.py"
    script.write_text(
        f"import sys\nsys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        f"from test_training_distributed import _worker\n_worker({str(out)!r})\n"
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script)],
        capture_output=True, text=True, timeout=240, env=env,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out


def test_two_cpu_ranks_end_with_identical_weights(two_ranks):
    tmp_path = two_ranks
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2
    assert r0["weights"].keys() == r1["weights"].keys()
    assert all(torch.equal(r0["weights"][k], r1["weights"][k]) for k in r0["weights"])
    # the ranks saw different windows (sharded sampling), the same number of steps, the same validation
    assert not torch.equal(r0["first_batch"], r1["first_batch"])
    assert r0["steps"] == r1["steps"] == 2 * 3  # ceil(48 / (8 * 2)) steps per epoch
    assert r0["val"] == r1["val"] and r0["val"]["windows"] == 12
    # checkpoints come from rank 0 only (one set, in the shared run dir)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["best.pt", "last.pt"]
    # and training really moved the weights away from rank 0's initialisation
    torch.manual_seed(100)
    from ddn_rl.systems import build_system

    init = build_system("ddn", OBS, A, T, config={"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8,
                                                  "planner": {"beam_width": 3}}).state_dict()
    assert not all(torch.equal(init[k], r0["weights"][k]) for k in init)


class _FixedShards:
    """The same global batch of windows at every step; under DDP each rank samples its even share of it."""

    def __init__(self, windows, rank: int = 0, world_size: int = 1):
        from ddn_rl.training.synthetic import SyntheticWindows

        self.data = SyntheticWindows(num_windows=16, horizon=T, obs_dim=OBS, num_actions=A, seed=3)
        self.num_windows = len(windows)
        self.ids = torch.as_tensor(windows).chunk(world_size)[rank]

    def sample(self):
        return self.data.get_windows(self.ids)


def _global_batch_losses(run_dir, rank: int = 0, world_size: int = 1) -> list[dict]:
    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system

    torch.manual_seed(0)  # the same initial weights everywhere (DDP would broadcast rank 0's anyway)
    system = build_system("ddn_no_p", OBS, A, T, config={"latent_dim": 8, "hidden_dim": 8})
    train = _FixedShards(list(range(16)), rank, world_size)
    optim = {"epochs": 2, "steps_per_epoch": 1, "lr": 1e-2, "scheduler": {"name": "none"}}
    return train_system(system, train, None, optim, run_dir, progress=False, seed=0).history


def test_train_losses_are_the_global_batch_means_on_every_rank(two_ranks, tmp_path):
    h0, h1 = (torch.load(two_ranks / f"history{r}.pt", weights_only=True)["history"] for r in (0, 1))
    single = _global_batch_losses(tmp_path)  # one process, the whole 16-window batch at each step
    losses = [k for k in single[0] if k.startswith("train/loss")]
    assert "train/loss" in losses and len(losses) > 1
    for epoch in range(2):
        for key in losses:
            # every rank logs the same (all-reduced) value, the one-process value on the same windows
            assert h0[epoch][key] == h1[epoch][key], (epoch, key)
            assert h0[epoch][key] == pytest.approx(single[epoch][key], rel=1e-5, abs=1e-6), (epoch, key)
