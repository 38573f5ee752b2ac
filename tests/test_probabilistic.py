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
    assert res["k"] == 2 and res["weights"] == "softmax"  # no plans_weight: auto = softmax of the scores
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


def test_k_nearest_neighbours_match_brute_force_with_ties():
    from ddn_rl.baselines.retrieval import nearest_neighbours

    g = torch.Generator().manual_seed(1)
    keys, query = torch.randn(37, 5, generator=g), torch.randn(9, 5, generator=g)
    keys[20] = keys[3]  # a tie: the smaller index first
    query[0] = keys[3]
    full = torch.cdist(query, keys).pow(2)
    for chunk in (1, 4, 36, 100):
        idx, d = nearest_neighbours(query, keys, "l2", chunk, k=6)
        assert idx.shape == (9, 6) and torch.allclose(d, full.gather(1, idx), atol=1e-4)
        assert torch.allclose(d, full.sort(dim=1).values[:, :6], atol=1e-4)
        assert idx[0, :2].tolist() == [3, 20]
        assert torch.equal(idx[:, 0], nearest_neighbours(query, keys, "l2", chunk)[0])
    assert nearest_neighbours(query, keys[:4], "l2", k=10)[0].shape == (9, 4)  # capped at the index size
    with pytest.raises(ValueError, match="k must be"):
        nearest_neighbours(query, keys, k=0)


def test_retrieval_and_random_return_k_weighted_plans():
    from ddn_rl.systems import build_system

    windows = Windows()
    rb = build_system("retrieval", 2, 6, 3, {"num_plans": 3, "standardize": False, "walkthrough_index": False})
    rb.fit(windows)
    out = collect_plans(rb, windows)
    assert out.plans.shape == (4, 3, 3) and np.allclose(out.plans_weight, 1 / 3)
    assert (out.plans[:, 0] == out.pred).all() and (np.diff(-out.plans_score, axis=1) >= 0).all()  # nearest first
    res = evaluate_uncertainty(out, num_actions=6, n_resamples=50)
    assert res["weights"] == "system" and res["metrics"] == pytest.approx(
        uncertainty_metrics(out.plans, out.gt, num_actions=6, weights=np.full((4, 3), 1 / 3)))
    assert evaluate_uncertainty(out, num_actions=6, weights="softmax", n_resamples=50)["weights"] == "softmax"

    def random_plans(k):
        system = build_system("random", 2, 6, 3, {"seed": 4, "num_plans": k})
        return collect_plans(system, windows)

    one, many = random_plans(1), random_plans(5)
    assert (one.pred == many.pred).all()  # the plan does not depend on K
    assert many.plans.shape == (4, 5, 3) and (many.plans[:, 0] == many.pred).all() and np.allclose(many.plans_weight, 0.2)
    assert not (many.plans[:, 1:] == many.plans[:, :1]).all()
    with pytest.raises(ValueError, match="num_plans"):
        build_system("random", 2, 6, 3, {"num_plans": 0})
