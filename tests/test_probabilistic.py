"""Probabilistic plans: systems that return their K best plans are scored with ModePrec, ModeRec, KL, NLL."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from ddn_rl.evaluation.evaluate import collect_plans, evaluate_uncertainty, plan_weights
from ddn_rl.metrics.uncertainty import uncertainty_metrics


class Windows:
    def iter_windows(self, batch_size):
        gt = torch.tensor([[1, 2, 3], [1, 4, 3], [5, 5, 5], [1, 2, 3]])
        yield TensorDict({"observation": torch.zeros(4, 3, 2), "goal_observation": torch.zeros(4, 3, 2), "action": gt,
                          "window": torch.arange(4)[:, None].expand(4, 3), "task": torch.zeros(4, 3, dtype=torch.long),
                          "episode": torch.tensor([7, 7, 8, 9])[:, None].expand(4, 3)}, [4, 3])


class TwoPlans:
    """Returns the truth's plan and a wrong one, with scores that favour the truth 3:1."""

    horizon = 3

    def plan(self, td):
        gt = torch.tensor([[1, 2, 3], [1, 4, 3], [5, 5, 5], [1, 2, 3]])
        wrong = torch.zeros_like(gt)
        td["plan"] = gt
        td["plans"] = torch.stack([gt, wrong], dim=1)
        td["plans_score"] = torch.log(torch.tensor([[3.0, 1.0]])).expand(4, 2)
        return td


def test_collect_plans_keeps_the_k_plans_and_scores_them():
    out = collect_plans(TwoPlans(), Windows())
    assert out.plans.shape == (4, 2, 3) and out.plans_score.shape == (4, 2) and out.video.tolist() == [7, 7, 8, 9]
    res = evaluate_uncertainty(out, num_actions=6)
    w = np.tile([0.75, 0.25], (4, 1))
    expected = uncertainty_metrics(out.plans, out.gt, num_actions=6, weights=w)
    assert res["metrics"] == pytest.approx(expected)
    assert res["k"] == 2 and res["weights"] == "softmax"
    assert res["metrics"]["mode_precision"] == pytest.approx(0.75)  # the weight on reference plans
    uniform = evaluate_uncertainty(out, num_actions=6, weights="uniform")
    assert uniform["metrics"]["mode_precision"] == pytest.approx(0.5)


def test_systems_without_k_plans_get_no_probabilistic_metrics():
    class One:
        horizon = 3

        def plan(self, td):
            td["plan"] = torch.zeros(td.shape[0], 3, dtype=torch.long)
            return td

    out = collect_plans(One(), Windows())
    assert out.plans is None and evaluate_uncertainty(out, num_actions=6) is None


def test_plan_weights():
    w = plan_weights(np.array([[0.0, 0.0], [-np.inf, -np.inf], [1000.0, 0.0]]))
    assert w.tolist()[0] == [0.5, 0.5] and w.tolist()[1] == [0.5, 0.5] and w[2, 0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="not one of"):
        plan_weights(np.zeros((1, 2)), "temperature")
