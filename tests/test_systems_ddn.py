"""The DDN systems: one class, three registrations; config validation; plan / order / loss."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from ddn_rl.systems import available_systems, build_system
from ddn_rl.systems.ddn import DDNSystem
from ddn_rl.training.synthetic import SyntheticWindows

SMALL = {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8, "planner": {"beam_width": 3}}
OBS, A, T = 10, 5, 3


def build(name, **extra):
    return build_system(name, obs_dim=OBS, num_actions=A, horizon=T, config={**SMALL, **extra})


def test_registered_as_configurations_of_one_class():
    assert {"ddn", "ddn_no_t", "ddn_no_p"} <= set(available_systems())
    full, no_t, no_p = build("ddn"), build("ddn_no_t"), build("ddn_no_p")
    for system in (full, no_t, no_p):
        assert isinstance(system, DDNSystem) and system.trainable
    assert full.ddn.forward_dynamics is not None and full.ddn.conjugate_dynamics is not None
    assert no_t.ddn.forward_dynamics is None and no_t.ddn.conjugate_dynamics is not None
    assert no_p.ddn.forward_dynamics is not None and no_p.ddn.conjugate_dynamics is None
    assert no_t.config["use_forward_dynamics"] is False and no_p.config["use_conjugate_dynamics"] is False


def test_config_is_resolved_json_and_rebuilds_the_same_architecture():
    system = build("ddn", loss={"alpha": 0.01, "action_input": "hard"})
    text = json.dumps(system.config)
    assert system.config["loss"]["alpha"] == 0.01 and system.config["latent_dim"] == 8
    again = build_system("ddn", OBS, A, T, config=json.loads(text))
    assert again.config == system.config
    assert list(again.state_dict()) == list(system.state_dict())
    assert all(k.startswith("ddn.") for k in system.state_dict())  # loss and planner own no weights


def test_unknown_and_conflicting_keys_are_named():
    with pytest.raises(ValueError, match=r"model\.latent_size: unknown key; known keys are \['activation', "):
        build("ddn", latent_size=4)
    with pytest.raises(ValueError, match=r"model\.loss\.alfa: unknown key; known keys are \['action_contrast_negatives', "):
        build("ddn", loss={"alfa": 1.0})
    with pytest.raises(ValueError, match="model.planner.beam_widht"):
        build("ddn", planner={"beam_widht": 2})
    with pytest.raises(ValueError, match="model.use_forward_dynamics"):
        build("ddn_no_t", use_forward_dynamics=True)
    with pytest.raises(ValueError, match="model.name"):
        build_system("ddn", OBS, A, T, config={**SMALL, "name": "ddn_no_p"})
    with pytest.raises(ValueError, match="model.latent_dim"):
        build("ddn", latent_dim=0)


@pytest.mark.parametrize("name", ["ddn", "ddn_no_t", "ddn_no_p"])
def test_plan_loss_and_order(name):
    system = build(name)
    data = SyntheticWindows(num_windows=6, horizon=T, obs_dim=OBS, num_actions=A, batch_size=4)
    batch = data.sample()
    out = system.loss(batch)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    td = TensorDict({"observation": batch["observation"][:, 0], "goal_observation": batch["goal_observation"][:, 0]}, [4])
    planned = system.plan(td)
    assert planned["plan"].shape == (4, T) and planned["plan"].dtype == torch.int64
    assert ((planned["plan"] >= 0) & (planned["plan"] < A)).all()
    assert system.training  # plan() restores the mode
    # a different horizon through td["horizon"]
    td2 = TensorDict({"observation": td["observation"], "goal_observation": td["goal_observation"],
                      "horizon": torch.full((4,), 2)}, [4])
    assert system.plan(td2)["plan"].shape == (4, 2)
    clips = torch.cat([batch["observation"][:, :1], batch["next", "observation"]], 1)
    perm = system.order(clips)
    assert perm.shape == (4, T + 1) and (perm[:, 0] == 0).all() and (perm[:, -1] == T).all()


def test_plan_rejects_bad_inputs():
    system = build("ddn")
    with pytest.raises(ValueError, match="width 7"):
        system.plan(TensorDict({"observation": torch.zeros(2, 7), "goal_observation": torch.zeros(2, 7)}, [2]))
    bad = torch.zeros(2, OBS)
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        system.plan(TensorDict({"observation": bad, "goal_observation": torch.zeros(2, OBS)}, [2]))
    with pytest.raises(ValueError, match="clips"):
        system.order(torch.zeros(2, 4, 3))


def test_set_planner_replans_the_same_weights():
    from ddn_rl.planners import BeamPlanner, PlanningInputError, QueuePlanner

    system = build("ddn", planner={"beam_width": 3, "chunk_size": 4})
    td = TensorDict({"observation": torch.randn(4, OBS), "goal_observation": torch.randn(4, OBS)}, [4])
    assert isinstance(system.planner(), BeamPlanner)
    weights = {k: v.clone() for k, v in system.state_dict().items()}
    options = system.set_planner({"type": "queue"})
    assert options == {"type": "queue", "beam_width": 3}  # the beam's chunk_size does not carry over
    assert isinstance(system.planner(), QueuePlanner) and system.config["planner"] == options
    assert system.plan(td.clone())["plan"].shape == (4, T)
    assert all(torch.equal(v, system.state_dict()[k]) for k, v in weights.items())
    with pytest.raises(PlanningInputError, match="planner.beam_widht"):
        system.set_planner({"beam_widht": 2}, prefix="planner")
    assert system.config["planner"] == options  # unchanged by the refused options


def test_model_configs_of_the_default_and_the_paper_preset():
    """ddn_rl/conf/model/ddn.yaml (this project's default) and ddn_paper.yaml (the paper) build and differ where documented."""
    from ddn_rl.pipeline import model_config

    default, paper = model_config("ddn"), model_config("ddn_paper")
    assert paper["planner"]["score"] == "distance" and paper["planner"]["prior_weight"] == 0.0
    assert paper["loss"]["state_input"] == "predicted" and paper["loss"]["goal_contrast_weight"] == 0.0
    assert paper["prior_head"] == "decoder"
    assert default["planner"]["score"] == "likelihood" and default["loss"]["goal_contrast_weight"] > 0
    for name, cfg in (("ddn", default), ("ddn_paper", paper)):
        small = {**cfg, "latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8, "planner": {**cfg["planner"], "beam_width": 3}}
        system = build_system(name, OBS, A, T, config=small)
        data = SyntheticWindows(num_windows=6, horizon=T, obs_dim=OBS, num_actions=A, batch_size=4)
        system.calibrate(data)
        assert system.ddn.goal_variance_for(0) is not None
        batch = data.sample()
        td = TensorDict({"observation": batch["observation"][:, 0], "goal_observation": batch["goal_observation"][:, 0]}, [4])
        assert system.plan(td)["plan"].shape == (4, T)
