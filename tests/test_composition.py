"""The DDN world model composed into TorchRL pipelines (issue 12, "Composition").

The latent env with dataset queries and TorchRL's standard transforms and collectors, TorchRL's own
CEM/MPPI planners on its relaxed action, the TensorDict views of f, g, h, T, the ``crosstask``
registration on ``import ddn_rl`` and an offline-RL loss reading a dataset batch.
"""

import subprocess
import sys
import warnings

import pytest
import torch
from tensordict import TensorDict

from ddn_rl.modules import DDNConfig, DualDynamicsNetwork

OBS, A, L = 12, 5, 6


def make_ddn(seed=0, **overrides):
    torch.manual_seed(seed)
    return DualDynamicsNetwork(OBS, A, DDNConfig(latent_dim=L, hidden_dim=8, prior_hidden=8, **overrides)).eval()


# ---- the TensorDict views (LatentWorldModel, g, h) ----------------------------------------------------
def test_latent_world_model_name_and_deprecated_alias():
    import torchrl.modules

    import ddn_rl.modules as modules
    from ddn_rl.modules import LatentWorldModel

    ddn = make_ddn()
    assert isinstance(ddn.world_model_module(), LatentWorldModel)
    assert LatentWorldModel is not torchrl.modules.WorldModel
    with pytest.warns(DeprecationWarning, match="LatentWorldModel"):
        old = modules.WorldModel
    assert old is LatentWorldModel
    with pytest.warns(DeprecationWarning):
        from ddn_rl.modules import WorldModel  # noqa: F401
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from ddn_rl.modules import LatentWorldModel as again  # noqa: F401  (no warning)


def test_action_embedding_and_decoder_modules():
    ddn = make_ddn()
    td = TensorDict({"action": torch.tensor([0, 3, A])}, [3])  # the start token embeds too
    ddn.action_embedding_module()(td)
    with torch.no_grad():
        assert torch.equal(td["action_embedding"], ddn.embed(td["action"]))
        ddn.action_decoder_module()(td)
        assert torch.allclose(td["action_logits"], ddn.action_decoder(td["action_embedding"]))
    assert td["action_logits"].shape == (3, A)
    soft = TensorDict({"probs": torch.softmax(torch.randn(2, A), -1)}, [2])
    ddn.action_embedding_module(in_key="probs", out_key="emb")(soft)
    with torch.no_grad():
        assert torch.allclose(soft["emb"], soft["probs"] @ ddn.action_embedding.all_actions(), atol=1e-6)


# ---- the crosstask dataset: registered on `import ddn_rl`, readable by offline-RL losses ---------------
@pytest.fixture(scope="module")
def toy_data(tmp_path_factory):
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.toy import write_toy_release

    tmp = tmp_path_factory.mktemp("composition")
    root = write_toy_release(tmp / "release", num_tasks=3, videos_per_task=6, min_segments=3, max_segments=7, seed=2)
    config = CurationConfig(annotations_root=str(root), split="random", vocabulary=133, val_fraction=0.2)
    return config, tmp / "cache"


REGISTRATION_SCRIPT = """
import sys, time
{before}
t0 = time.perf_counter()
import ddn_rl
dt = time.perf_counter() - t0
assert {torch_absent} or 'torch' in sys.modules
print('torch imported by import ddn_rl:', 'torch' in sys.modules, 'torchrl:', 'torchrl' in sys.modules)
from torchrl.data.datasets import load_dataset
from ddn_rl.data.curation import CurationConfig
config = CurationConfig(**{config!r})
ds = load_dataset('crosstask:train', horizon=3, config=config, root={root!r}, batch_size=2)
print(type(ds).__name__, ds.split, ds.sample().batch_size)
"""


@pytest.mark.parametrize("torchrl_first", [False, True])
def test_import_ddn_rl_registers_crosstask_lazily(toy_data, torchrl_first):
    config, cache = toy_data
    before = "import torchrl.data.datasets" if torchrl_first else ""
    script = REGISTRATION_SCRIPT.format(
        before=before, torch_absent=not torchrl_first, root=str(cache),
        config={"annotations_root": config.annotations_root, "split": "random", "vocabulary": 133, "val_fraction": 0.2},
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    if not torchrl_first:  # import ddn_rl stays cheap: neither torch nor torchrl
        assert "torch imported by import ddn_rl: False torchrl: False" in out.stdout
    assert "CrossTaskPlanning train torch.Size([2, 3])" in out.stdout


def test_window_batches_carry_reward_and_next_entries(toy_data):
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.data.queries import GOAL_REWARD, STEP_REWARD
    from ddn_rl.training.synthetic import SyntheticWindows

    config, cache = toy_data
    for batch in (CrossTaskPlanning("train", horizon=3, config=config, root=cache, batch_size=4).sample(),
                  SyntheticWindows(num_windows=8, horizon=3, batch_size=4).sample()):
        reward = batch["next", "reward"]
        assert reward.shape == (4, 3, 1) and reward.dtype == torch.float32
        assert (reward[:, :-1] == STEP_REWARD).all() and (reward[:, -1] == GOAL_REWARD).all()
        assert torch.equal(batch["next", "done"], batch["next", "terminated"])
        assert torch.equal(batch["next", "goal_observation"], batch["goal_observation"])
        assert torch.equal(batch["next", "prev_action"], batch["action"])
        assert torch.equal(batch["next", "step_count"], batch["step_count"] + 1)
        # the next step's prev_action is the root's one step on
        assert torch.equal(batch["next", "prev_action"][:, :-1], batch["prev_action"][:, 1:])


class _GoalQNet(torch.nn.Module):
    def __init__(self, obs_dim, num_actions):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(2 * obs_dim, 16), torch.nn.ReLU(), torch.nn.Linear(16, num_actions))

    def forward(self, observation, goal_observation):
        return self.net(torch.cat([observation, goal_observation], -1))


@pytest.mark.parametrize("loss_name", ["DQNLoss", "DiscreteCQLLoss"])
def test_torchrl_offline_rl_loss_reads_a_dataset_batch(toy_data, loss_name):
    import torchrl.objectives
    from torchrl.data import Categorical
    from torchrl.modules import QValueActor

    from ddn_rl.data.dataset import CrossTaskPlanning

    config, cache = toy_data
    ds = CrossTaskPlanning("train", horizon=3, config=config, root=cache, batch_size=4)
    torch.manual_seed(0)
    qnet = QValueActor(_GoalQNet(ds.obs_dim, ds.num_actions), in_keys=["observation", "goal_observation"],
                       spec=Categorical(ds.num_actions), action_space="categorical")
    loss = getattr(torchrl.objectives, loss_name)(qnet, action_space="categorical", delay_value=True)
    loss.make_value_estimator(gamma=0.99)
    out = loss(ds.sample())
    values = [v for k, v in out.items() if k.startswith("loss")]
    assert values and all(torch.isfinite(v).all() for v in values)
    sum(values).backward()
    assert all(p.grad is not None for p in qnet.parameters())
