"""Re-plan a trained DDN checkpoint with other planner settings (beam width, score, goal term).

    python benchmarks/ddn_replan.py CKPT --features standin_v2 --split val \
        --planner score=likelihood,goal_term=final,beam_width=50

Prints one JSON line per planner (SR / mAcc / mIoU / first / last step, %); ``--walkthrough`` adds
one line with the walkthrough (Algorithm 2) pairwise accuracy and Hamming distance of the checkpoint's
own ordering and, for comparison, of the ordering by latent proximity in the same latent space (the
w/o-T rule). The weights are untouched: this separates what the search adds from what training adds.
"""

from __future__ import annotations

import argparse
import json
import sys

import yaml


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint")
    parser.add_argument("--features", default="standin")
    parser.add_argument("--split", default="val", choices=["val", "test"])
    parser.add_argument("--planner", action="append", default=[], help="comma-separated key=value planner options")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--walkthrough", action="store_true", help="also score walkthrough planning")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from ddn_rl.data.curation import CurationConfig
    from ddn_rl.data.dataset import CrossTaskPlanning
    from ddn_rl.evaluation.evaluate import collect_plans, evaluate_planning, evaluate_walkthrough
    from ddn_rl.training.checkpoint import load_system

    system = load_system(args.checkpoint)
    system.eval()
    data = CrossTaskPlanning(args.split, horizon=system.horizon, config=CurationConfig(features=args.features), batch_size=256)
    rows = []
    for spec in args.planner or [""]:
        options = {k: yaml.safe_load(v) for k, _, v in (item.partition("=") for item in spec.split(",") if item)}
        system.set_planner(options)
        m = evaluate_planning(collect_plans(system, data), n_resamples=100)["metrics"]
        row = {"checkpoint": args.checkpoint, "split": args.split, "planner": system.config["planner"],
               **{k: round(100 * float(m[k]), 2) for k in ("success_rate", "mean_accuracy", "miou", "first_step_accuracy", "last_step_accuracy")}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.walkthrough:
        from ddn_rl.planners.walkthrough import WalkthroughPlanner

        row = {"checkpoint": args.checkpoint, "split": args.split, "walkthrough": {}}
        for name, planner in (("own", None), ("latent_proximity", WalkthroughPlanner(system.ddn, mode="no_t"))):
            system.__dict__["_walkthrough"] = planner  # None: the system's own (rebuilt lazily)
            m = evaluate_walkthrough(system, data, n_resamples=100)["metrics"]
            row["walkthrough"][name] = {"pairwise_accuracy": round(100 * float(m["pairwise_accuracy"]), 2),
                                        "hamming_distance": round(float(m["hamming_distance"]), 3)}
        system.__dict__["_walkthrough"] = None
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.out:
        from ddn_rl.utils.io import append_lines

        append_lines(args.out, [json.dumps(r) for r in rows])  # whole lines, a torn tail of a killed run cut


if __name__ == "__main__":
    sys.exit(main())
