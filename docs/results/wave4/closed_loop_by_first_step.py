"""Closed vs open loop per window, split by whether the first step was right (docs/results.md, "Closed loop").

    PYTHONPATH=. python docs/results/wave4/closed_loop_by_first_step.py v1   # or v2; needs session 3's
    # kept T = 3 checkpoints under /work/runs/t3-{v1,v2} (recipes/compare.py keep_checkpoints=true)

Output of session 4: closed_loop_by_first_step.txt beside this file.
"""
import sys, numpy as np, torch
torch.set_num_threads(1)
from ddn_rl.training.checkpoint import load_system
from ddn_rl.data.curation import CurationConfig
from ddn_rl.data.dataset import CrossTaskPlanning
from ddn_rl.evaluation.closed_loop import collect_closed_loop
from ddn_rl.evaluation.evaluate import collect_plans
gen = sys.argv[1]
feat = {"v1": "standin", "v2": "standin_v2"}[gen]
system = load_system(f"/work/runs/t3-{gen}/runs/T3/seed0/ddn/checkpoints/best.pt").eval()
test = CrossTaskPlanning("test", horizon=3, config=CurationConfig(features=feat))
o = collect_plans(system, test, batch_size=1024)
c = collect_closed_loop(system, test, batch_size=1024)
gt = c.gt; ok_c = c.actions == gt; ok_o = o.pred == o.gt
assert (o.gt == gt).all() and (ok_c[:, 0] == ok_o[:, 0]).all()
print("# DDN seed 0 (session 3 T = 3 checkpoint): closed loop (P's state carried) vs open loop, by first step")
for name, ok in (("closed", ok_c), ("open", ok_o)):
    r, w = ok[:, 0], ~ok[:, 0]
    print(gen, name, "SR %.2f" % (100 * ok.all(1).mean()),
          "later steps right | step1 right: %.1f %.1f" % tuple(100 * ok[r, 1:].mean(0)),
          "| step1 wrong: %.1f %.1f" % tuple(100 * ok[w, 1:].mean(0)),
          "all later right | s1 right %.1f | s1 wrong %.1f" % (100 * ok[r, 1:].all(1).mean(), 100 * ok[w, 1:].all(1).mean()))
