"""Planning with an unknown horizon: mixed-length metrics, the length rules, calibration, the evaluation, the recipe."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from recipe_modules import compose_recipe, loaded_recipe
import torch
from tensordict import TensorDict

from ddn_rl.evaluation.variable_horizon import KNOWN, choose_plans, collect_length_candidates, evaluate_mixed_lengths
from ddn_rl.metrics.planning import MetricInputError, per_sample_metrics
from ddn_rl.metrics.variable_length import length_confusion, mixed_length_metrics
from ddn_rl.planners.calibration import calibrate_stop_epsilon, goal_variance_in_use
from ddn_rl.planners.horizon import (
    LengthCandidates,
    PlanningInputError,
    VariableHorizonPlanner,
    choose_length,
    length_log_prior,
    length_scores,
    parse_rule,
    plan_every_length,
    stop_distance,
)
from ddn_rl.systems import build_system
from ddn_rl.training.synthetic import SyntheticWindows

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "variable_horizon.py"
SMALL_DDN = {"latent_dim": 8, "hidden_dim": 8, "prior_hidden": 8}


def _data(horizon, num=6, split="test"):
    return SyntheticWindows(num_windows=num, horizon=horizon, obs_dim=6, num_actions=5, split=split, sequence_length=7)


def _queries(data):
    w = data.get_windows(torch.arange(data.num_windows))
    return w, TensorDict({"observation": w["observation"][:, 0], "goal_observation": w["goal_observation"][:, 0]}, [w.shape[0]])


# metrics ------------------------------------------------------------------------------------------
def test_mixed_length_metrics_are_the_fixed_horizon_ones_when_every_length_is_right():
    rng = np.random.default_rng(0)
    gt, pred = rng.integers(0, 4, (20, 3)), rng.integers(0, 4, (20, 3))
    pred[:5] = gt[:5]
    mixed = mixed_length_metrics(pred, np.full(20, 3), gt, np.full(20, 3), per_sample=True)
    fixed = per_sample_metrics(pred, gt)
    for key in ("success_rate", "mean_accuracy", "miou"):
        np.testing.assert_allclose(mixed[key], fixed[key])
    assert (mixed["length_accuracy"] == 1).all() and (mixed["length_error"] == 0).all()


def test_wrong_lengths_fail_sr_miss_steps_in_macc_and_count_in_the_sets():
    gt = [[1, 2, 3, -1, -1], [1, 2, 3, 4, 5], [0, 0, 1, -1, -1]]
    pred = [[1, 2, 3, 4, -1], [1, 2, -1, -1, -1], [0, 0, 1, -1, -1]]
    m = mixed_length_metrics(pred, [4, 2, 3], gt, [3, 5, 3], per_sample=True)
    assert m["success_rate"].tolist() == [0.0, 0.0, 1.0]  # a right prefix of the wrong length fails
    assert m["mean_accuracy"].tolist() == [1.0, 0.4, 1.0]  # extra steps unscored, missing ones wrong
    assert m["miou"].tolist() == [0.75, 0.4, 1.0]  # {1,2,3,4} vs {1,2,3}; {1,2} vs {1..5}
    assert m["length_error"].tolist() == [1.0, 3.0, 0.0]
    assert length_confusion([4, 2, 3], [3, 5, 3], [2, 3, 4, 5]).tolist() == [[0, 0, 0, 0], [0, 1, 1, 0], [0, 0, 0, 0], [1, 0, 0, 0]]


def test_mixed_length_metrics_reject_bad_inputs():
    with pytest.raises(MetricInputError, match=r"pred_length must be in \[1, 2\]"):
        mixed_length_metrics([[1, 2]], [3], [[1, 2]], [2])
    with pytest.raises(MetricInputError, match="negative action ids within"):
        mixed_length_metrics([[1, -1]], [2], [[1, 2]], [2])
    with pytest.raises(MetricInputError, match="windows"):
        mixed_length_metrics([[1, 2]], [2], [[1, 2], [1, 2]], [2, 2])
    with pytest.raises(MetricInputError, match="integer"):
        mixed_length_metrics([[1.0, 2.0]], [2], [[1, 2]], [2])


# rules --------------------------------------------------------------------------------------------
def _candidates(**kw):
    plans = torch.tensor([[[0, 1, -1], [0, 1, 2]], [[3, 3, -1], [3, 3, 4]]])
    return LengthCandidates((2, 3), plans, latent_dim=4, **kw)


def test_likelihood_rule_is_log_p_plus_the_normalised_gaussian_of_each_length():
    log_prob = torch.tensor([[-1.0, -2.0], [-1.0, -1.5]])
    distance = torch.tensor([[0.5, 0.1], [0.2, 0.2]])
    variances = {2: torch.tensor([0.25, 1.0]), 3: torch.tensor([0.5, 1.0, 1.0])}
    found = _candidates(log_prob=log_prob, distance=distance)
    scores = length_scores(found, "likelihood", variances)
    for b in range(2):
        for j, (t, var) in enumerate(((2, 0.25), (3, 0.5))):
            expected = float(log_prob[b, j]) - 4 * float(distance[b, j]) / (2 * var) - 2 * math.log(2 * math.pi * var)
            assert float(scores[b, j]) == pytest.approx(expected, rel=1e-5)
    assert choose_length(found, "likelihood", goal_variances=variances).tolist() == scores.argmax(1).tolist()
    with pytest.raises(PlanningInputError, match="goal variance for lengths \\[3\\]"):
        length_scores(found, "likelihood", {2: torch.tensor([1.0])})


def test_log_prob_prefers_short_plans_until_the_prior_says_otherwise():
    found = _candidates(log_prob=torch.tensor([[-1.0, -1.5], [-1.0, -1.2]]))
    assert choose_length(found, "log_prob").tolist() == [0, 0]
    prior = length_log_prior({2: 1, 3: 3}, (2, 3))  # log 1/4, log 3/4: +1.10 nats for length 3
    assert choose_length(found, "log_prob", log_prior=prior).tolist() == [1, 1]
    plan, length = found.plan_at(torch.tensor([1, 0]))
    assert plan.tolist() == [[0, 1, 2], [3, 3, -1]] and length.tolist() == [3, 2]


def test_epsilon_stops_at_the_first_length_within_and_nearest_takes_the_best_score():
    found = _candidates(distance=torch.tensor([[0.3, 0.05], [0.09, 0.01]]), score=torch.tensor([[-2.0, -1.0], [-1.0, -1.0]]))
    assert choose_length(found, "epsilon", epsilon=0.1).tolist() == [1, 0]
    assert choose_length(found, "epsilon", epsilon=0.0).tolist() == [1, 1]  # none within: the closest
    assert choose_length(found, "nearest").tolist() == [1, 0]  # ties: the shorter
    variances = {2: torch.tensor([0.1, 1.0]), 3: torch.tensor([0.5, 1.0, 1.0])}  # relative: [[3.0, 0.1], [0.9, 0.02]]
    assert torch.allclose(stop_distance(found, "epsilon_relative", variances), torch.tensor([[3.0, 0.1], [0.9, 0.02]]))
    assert choose_length(found, "epsilon_relative", goal_variances=variances, epsilon=0.5).tolist() == [1, 1]
    with pytest.raises(PlanningInputError, match="goal variance"):
        choose_length(found, "epsilon_relative", epsilon=0.5)
    with pytest.raises(PlanningInputError, match="epsilon"):
        choose_length(found, "epsilon")
    with pytest.raises(PlanningInputError, match=r"needs Σ log P"):
        choose_length(found, "log_prob")
    for bad in ("epsilon+prior", "nearest+prior", "stop", "likelihood+x"):
        with pytest.raises(PlanningInputError, match="rule"):
            parse_rule(bad)


def test_stop_epsilon_calibration_picks_the_threshold_with_the_most_true_lengths():
    gen = torch.Generator().manual_seed(0)
    true = torch.randint(0, 3, (200,), generator=gen)
    # each window's distance drops below 0.5 at its true length and stays there
    distance = torch.where(torch.arange(3)[None] >= true[:, None], 0.3, 0.9) + 0.1 * torch.rand(200, 3, generator=gen)
    eps, acc = calibrate_stop_epsilon(distance, true)
    assert acc == 1.0 and 0.3 <= eps < 0.9
    with pytest.raises(PlanningInputError, match="true_index"):
        calibrate_stop_epsilon(distance, torch.full((200,), 3))
    with pytest.raises(PlanningInputError, match=r"\[N, L\]"):
        calibrate_stop_epsilon(distance[0], true)


def test_goal_variance_in_use_restores_the_calibration_even_after_an_error():
    system = build_system("ddn", 6, 5, 3, SMALL_DDN)
    ddn = system.ddn
    ddn.goal_variance[:3] = torch.tensor([1.0, 2.0, 3.0])
    with pytest.raises(RuntimeError, match="inside"):
        with goal_variance_in_use(ddn, torch.tensor([0.5])):
            assert ddn.goal_variance_for(0) == 0.5 and ddn.goal_variance_for(2) == 0.5  # the rest: 0, the nearest below
            raise RuntimeError("inside")
    assert ddn.goal_variance[:3].tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(PlanningInputError, match="positive"):
        with goal_variance_in_use(ddn, torch.tensor([0.0])):
            pass


# planning every length ------------------------------------------------------------------------------
def test_every_length_is_the_systems_own_plan_with_that_lengths_calibration():
    system = build_system("ddn", 6, 5, 3, SMALL_DDN)
    _, td = _queries(_data(3))
    seen = {}
    plan = system.plan

    def spying_plan(query):
        seen[int(query["horizon"][0])] = system.ddn.goal_variance_for(0)
        return plan(query)

    system.plan = spying_plan
    variances = {2: torch.tensor([0.2, 0.4]), 3: torch.tensor([0.3, 0.5, 0.7]), 4: torch.tensor([0.4, 0.6, 0.8, 0.9])}
    found = plan_every_length(system, td.clone(), [4, 2, 3], variances)
    assert found.lengths == (2, 3, 4) and seen == pytest.approx({2: 0.2, 3: 0.3, 4: 0.4})
    assert system.ddn.goal_variance_for(0) is None  # restored: uncalibrated
    for j, t in enumerate(found.lengths):
        with goal_variance_in_use(system.ddn, variances[t]):
            alone = plan(td.clone().set("horizon", torch.full((6,), t)))
        assert torch.equal(found.plans[:, j, :t], alone["plan"]) and (found.plans[:, j, t:] == -1).all()
        assert torch.allclose(found.log_prob[:, j], alone["plan_log_prob"])
        goal = system.ddn.encode(td["goal_observation"])
        assert torch.allclose(found.distance[:, j], (alone["plan_states"][:, -1] - goal).pow(2).mean(-1), atol=1e-6)
    no_t = plan_every_length(build_system("ddn_no_t", 6, 5, 3, SMALL_DDN), td.clone(), [2, 3])
    assert no_t.distance is None and no_t.log_prob is not None  # P alone has no predicted states


def test_retrieval_per_length_finds_each_training_window_at_its_own_length():
    trains = {t: _data(t, num=10, split="train") for t in (2, 3, 4)}
    systems = {}
    for t, data in trains.items():
        systems[t] = build_system("retrieval", 6, 5, t, {"walkthrough_index": False})
        systems[t].fit(data)
    outcome = collect_length_candidates(systems, trains, batch_size=4)
    plan, length = choose_plans(outcome, "nearest")
    assert np.array_equal(length, outcome.gt_length)  # distance 0 at its own length only
    result = evaluate_mixed_lengths(outcome, plan, length, n_resamples=50)
    assert result["metrics"]["success_rate"] == 1.0 and result["by_true_length"][4]["num_windows"] == 10
    assert result["confusion"] == [[10, 0, 0], [0, 10, 0], [0, 0, 10]]
    planner = VariableHorizonPlanner(systems, [2, 3, 4], rule="nearest")
    w, td = _queries(trains[3])
    out = planner.plan(td)
    assert out["plan_length"].tolist() == [3] * 10 and torch.equal(out["plan"][:, :3], w["action"])


def test_known_rule_is_each_windows_true_length_and_lengths_outside_are_refused():
    system = build_system("ddn_no_t", 6, 5, 3, SMALL_DDN)
    tests = {t: _data(t, num=5) for t in (2, 3)}
    outcome = collect_length_candidates(system, tests, batch_size=3)
    plan, length = choose_plans(outcome, KNOWN)
    assert np.array_equal(length, outcome.gt_length)
    for t in (2, 3):
        rows = outcome.gt_length == t
        assert np.array_equal(plan[rows, :t], outcome.candidates.plans[torch.as_tensor(rows), t - 2, :t].numpy())
    r = evaluate_mixed_lengths(outcome, plan, length, n_resamples=50)
    assert r["metrics"]["length_accuracy"] == 1.0 and r["chosen_length_share"] == {2: 0.5, 3: 0.5}
    with pytest.raises(ValueError, match="prior"):
        choose_plans(outcome, "log_prob+prior")
    with pytest.raises(ValueError, match=r"lengths \[3\]"):
        collect_length_candidates(system, tests, lengths=[2])


# the recipe -------------------------------------------------------------------------------------
def compose(*overrides: str):
    return compose_recipe("variable_horizon", *overrides)


@pytest.fixture(scope="module")
def recipe():
    with loaded_recipe("variable_horizon") as module:
        yield module


def test_presets_compose_and_bad_options_name_the_key(recipe):
    from omegaconf import OmegaConf, open_dict

    base = compose()
    opts = recipe.check_options(base)
    assert opts["lengths"] == [3, 4, 5, 6] and opts["systems"] == ["ddn", "ddn_no_t", "retrieval"]
    assert "epsilon" in opts["rules"]["ddn"] and opts["rules"]["retrieval"] == ["nearest", "length_head"]
    assert recipe.check_options(compose("variable_horizon=smoke"))["lengths"] == [3, 4]
    assert recipe.check_options(compose("systems=[diffusion]"))["rules"] == {"diffusion": []}  # the known-length row only

    def changed(**values):
        cfg = base.copy()
        with open_dict(cfg):
            for key, value in values.items():
                OmegaConf.update(cfg, key, value, merge=False)
        return cfg

    for values, message in (({"t_min": 5, "t_max": 4}, "t_min: 5 is greater than t_max 4"), ({"t_min": 4, "t_max": 4}, "t_min = t_max"),
                            ({"t_min": 0}, "t_min"), ({"train_horizon": 0}, "train_horizon"), ({"systems": []}, "systems"),
                            ({"systems": ["ddn", "ddn"]}, "systems"), ({"rules.upn": "nearest"}, "rules.upn"),
                            ({"rules.ddn": ["stop"]}, "rules.ddn"), ({"rules.ddn": ["epsilon+prior"]}, "rules.ddn"),
                            ({"checkpoints": {"retrieval": "a.pt"}}, "checkpoints.retrieval"),
                            ({"checkpoints": {"ddn": {3: "a.pt"}}}, "checkpoints.ddn"), ({"confidence": 1.5}, "confidence"),
                            ({"train_horizons": [3, 4, 3]}, "train_horizons: 3 is repeated"), ({"train_horizons": [3]}, "train_horizons"),
                            ({"train_horizons": []}, "train_horizons"), ({"stop_head": {"epoch": 2}}, "stop_head: unknown keys"),
                            ({"rules.ddn": ["learned_stop+prior"]}, "rules.ddn")):
        with pytest.raises(ValueError, match=message):
            recipe.check_options(changed(**values))


def test_a_length_no_split_holds_names_t_min_and_t_max(recipe, tmp_path, monkeypatch):
    """The split that lacks the length is curation's to find; the message says which option asked for it."""
    from ddn_rl.utils.config import ConfigError

    def load_splits(cfg, t, splits):
        if t == 4:
            raise ConfigError("split 'val' has no 4-step windows with these options")
        return {}

    monkeypatch.setattr(recipe, "load_splits", load_splits)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"^t_min/t_max: the lengths 3…4 need 4-step windows in every split: split 'val' has no 4-step"):
        recipe.run(compose("variable_horizon=smoke", "systems=[retrieval]", "num_threads=null"))


def test_a_rule_the_system_cannot_use_fails_before_the_long_passes(recipe):
    no_t = build_system("ddn_no_t", 6, 5, 3, SMALL_DDN)
    prior = length_log_prior({2: 3, 3: 1}, [2, 3])
    recipe.probe_rules(no_t, "ddn_no_t", ["log_prob", "log_prob+prior"], _data(2), [2, 3], prior, None)
    with pytest.raises(ValueError, match=r"rules.ddn_no_t: length rule 'likelihood' needs T's predicted states"):
        recipe.probe_rules(no_t, "ddn_no_t", ["log_prob", "likelihood"], _data(2), [2, 3], prior, None)


@pytest.mark.slow  # a recipe subprocess run
def test_smoke_run_writes_the_table_and_every_rule(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(RECIPE), "variable_horizon=smoke", f"data.cache_root={tmp_path / 'cache'}", f"hydra.run.dir={run_dir}",
           "train_horizons=[3,4]"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    text = (run_dir / "tables.md").read_text()
    assert "NOT the real CrossTask features" in text and "length acc" in text
    for label in ("DDN: known T (reference)", "DDN: likelihood + length prior", "DDN: ε-stop (ε = ", "DDN w/o T: Σ log P",
                  "DDN: ε-stop, relative to σ²_T (ε = ", "Retrieval-Based: nearest window", "predicted end's mean",
                  "DDN: learned stop", "DDN w/o T: learned stop", "Retrieval-Based: length head"):
        assert label in text, label
    results = json.loads((run_dir / "results.json").read_text())
    assert results["lengths"] == [3, 4] and set(results["results"]) == {"ddn", "ddn_no_t", "retrieval"}
    for name, per_rule in results["results"].items():
        assert per_rule["known"]["metrics"]["length_accuracy"] == 1.0, name
        for rule, r in per_rule.items():
            m = r["metrics"]
            assert 0.0 <= m["success_rate"] <= m["length_accuracy"] <= 1.0 and m["success_rate"] <= m["mean_accuracy"], (name, rule)
            assert sum(map(sum, r["confusion"])) == r["num_windows"] == sum(results["test_windows"].values())
    assert set(results["calibration"]["ddn"]["epsilon"]) == {"epsilon", "epsilon_relative"}
    assert len(results["calibration"]["ddn"]["goal_variance"]["4"]) == 4
    assert results["diagnostics"]["ddn_no_t"]["distance"] is None and len(results["diagnostics"]["ddn"]["distance"]) == 2
    assert set(results["heads"]) == {"stop_head/ddn", "stop_head/ddn_no_t", "length_head"}
    assert results["heads"]["length_head"]["windows"] == results["train_windows"]  # fitted on the training windows of every length
    assert "windows of 3–4 steps" in results["systems"]["ddn"]["trained_on"]
