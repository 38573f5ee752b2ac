"""DDN ablations: train one DDN (or w/o T) configuration, then plan with several plan scores.

Each run trains with the compare preset's schedule (Adam 1e-3, batch 256, validation every 2
epochs, model selection on the validation split) and appends one JSON line per planner to
``--out``: SR / mAcc / mIoU and first/last-step accuracy, on ``val`` by default; ``--split test``
is for the final configurations only (test is looked at once per configuration).

    python benchmarks/ddn_ablation.py --name observed_after --loss state_input=observed_after \
        --planners distance likelihood --features standin --horizon 3 --seed 0

Loss and model options are ``key=value`` (values parsed as YAML); planners are preset names of
:data:`PLANNERS`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import yaml

PLANNERS = {
    "distance": {"score": "distance", "prior_weight": 0.0},
    "distance_lp1": {"score": "distance", "prior_weight": 1.0},
    "distance_lp10": {"score": "distance", "prior_weight": 10.0},
    "likelihood": {"score": "likelihood", "prior_weight": 1.0, "goal_term": "every"},
    "likelihood_final": {"score": "likelihood", "prior_weight": 1.0, "goal_term": "final"},
    "prior_only": {"mode": "no_t"},
}


def parse_kv(items):
    out = {}
    for item in items or []:
        key, _, value = item.partition("=")
        out[key] = yaml.safe_load(value)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", required=True)
    parser.add_argument("--system", default="ddn")
    parser.add_argument("--loss", nargs="*", default=[])
    parser.add_argument("--model", nargs="*", default=[])
    parser.add_argument("--planners", nargs="*", default=["distance", "likelihood"])
    parser.add_argument("--select", default=None, help="planner preset used for validation (model selection); default: the model config's")
    parser.add_argument("--features", default="standin")
    parser.add_argument("--horizon", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--split", default="val", choices=["val", "test"])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default="benchmarks/results/ddn_ablation.jsonl")
    parser.add_argument("--save", default=None, help="folder to keep the selected checkpoint in (for re-planning)")
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from ddn_rl.conf import model_config_path
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.evaluation.evaluate import collect_plans, evaluate_planning
    from ddn_rl.systems import build_system
    from ddn_rl.training import train_system
    from ddn_rl.training.checkpoint import load_checkpoint

    config = CurationConfig(features=args.features)
    data = {s: CrossTaskPlanning(s, horizon=args.horizon, config=config, batch_size=256) for s in ("train", "val", args.split)}
    model = yaml.safe_load(model_config_path(args.system).read_text())
    model.pop("name")
    model.update(parse_kv(args.model))
    model["loss"] = {**model.get("loss", {}), **parse_kv(args.loss)}
    if args.select is not None and args.system == "ddn":
        model["planner"] = {**model.get("planner", {}), **PLANNERS[args.select]}
    system = build_system(args.system, data["train"].obs_dim, data["train"].num_actions, args.horizon, model)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as run_dir:
        result = train_system(system, data["train"], data["val"],
                              {"epochs": args.epochs, "lr": args.lr, "val_every": 2, "val_batch_size": 1024},
                              run_dir, seed=args.seed, progress=False)
        system.load_state_dict(load_checkpoint(result.best_checkpoint)["model"])
        if args.save:
            from ddn_rl.training.resume import atomic_copy

            atomic_copy(result.best_checkpoint, Path(args.save, f"{args.name}-{args.system}-{args.features}-T{args.horizon}-s{args.seed}.pt"))
    train_s = time.perf_counter() - t0
    system.eval()
    last = result.history[-1]
    rows = []
    full = args.system in ("ddn", "ddn_paper")
    planners = args.planners if full else ["prior_only"]
    for name in planners:
        options = PLANNERS[name]
        if full:
            system.set_planner(options)
        t1 = time.perf_counter()
        m = evaluate_planning(collect_plans(system, data[args.split]), n_resamples=200)["metrics"]
        row = {
            "name": args.name, "system": args.system, "features": args.features, "horizon": args.horizon,
            "seed": args.seed, "epochs": args.epochs, "lr": args.lr, "split": args.split, "planner": name, "select": args.select,
            "loss": model["loss"], "model": parse_kv(args.model), "best_epoch": result.best_epoch,
            "train_s": round(train_s, 1), "plan_s": round(time.perf_counter() - t1, 2),
            "goal_variance": [round(v, 4) for v in system.ddn.goal_variance.tolist() if v > 0] if hasattr(system, "ddn") else None,
            "train_latent_error_relative": last.get("train/latent_error_relative"),
            "train_latent_std": last.get("train/latent_std"),
            **{k: round(100 * float(m[k]), 2) for k in ("success_rate", "mean_accuracy", "miou", "first_step_accuracy", "last_step_accuracy")},
        }
        rows.append(row)
        print(json.dumps({k: row[k] for k in ("name", "features", "horizon", "seed", "planner", "success_rate", "mean_accuracy", "miou",
                                              "first_step_accuracy", "last_step_accuracy", "best_epoch", "train_s")}), flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    from ddn_rl.utils.io import append_lines

    append_lines(args.out, [json.dumps(r) for r in rows])  # one line per planner; a torn tail of a killed run is cut


if __name__ == "__main__":
    sys.exit(main())
