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
