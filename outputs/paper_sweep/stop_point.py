"""What the paper-silent rule at the stop point does to the gated RPF agents' in-distribution collisions.

Give way and the fallback a_safe target the near edge of the crossing; once the ego's front is past that
edge they drive on (``env.give_way_past_stop=drive_on``, the default the sweep trained with) or brake to a
stop where the ego is (``brake``). This plays the fixed 100 test episodes with every RPF agent of an
evaluated sweep folder, gated at c_v^safe = 0.2 and at its suggested value (from its evaluation.json),
under both rules, and tells each gated collision (:meth:`rpf_torchrl.evaluation.Episodes.collision_account`).

    OMP_NUM_THREADS=1 python outputs/paper_sweep/stop_point.py <sweep folder> <out.json>
"""
import json
import math
import sys
from dataclasses import replace

import torch

from rpf_torchrl.evaluation import TestSet, load_agent
from rpf_torchrl.reproduce import find_runs

torch.set_num_threads(1)
folder, out = sys.argv[1], sys.argv[2]
result = {}
for seed, run in sorted(find_runs(folder)["rpf"].items()):
    net, cfg = load_agent(run / "agent.pt")
    suggested = json.loads((run / "evaluation.json").read_text())["suggested_cv_safe"]
    rows = {}
    for rule in ("drive_on", "brake"):
        ts = TestSet(replace(cfg.env, give_way_past_stop=rule), cfg.evaluation)
        plain = ts.run(net)
        for name, thr in (("greedy", math.inf), ("gated", cfg.agent.cv_safe), ("gated_suggested", suggested)):
            eps = plain if name == "greedy" else ts.run(net, cv_safe=thr)
            rows[f"{rule}/{name}"] = {
                "collisions": int(eps.collision.sum()), "goals": int(eps.goal.sum()),
                "fallback_episodes": int(eps.fallback_any.sum()),
                "account": eps.collision_account(plain, fallback_decel=cfg.env.fallback_max_decel) if name != "greedy" else [],
            }
    result[f"rpf_seed{seed}"] = {"step": int(json.loads((run / "evaluation.json").read_text())["step"]),
                                 "suggested_cv_safe": suggested, **rows}
    print(seed, {k: (v["collisions"], v["goals"]) for k, v in rows.items()}, flush=True)
with open(out, "w") as f:
    json.dump(result, f, indent=1)
for key in next(iter(result.values())):
    if "/" in key:
        print(f"{key:26s} collisions {sum(r[key]['collisions'] for r in result.values()):3d}, goals "
              f"{sum(r[key]['goals'] for r in result.values()):3d}, episodes with a_safe "
              f"{sum(r[key]['fallback_episodes'] for r in result.values()):3d} (of {100 * len(result)})")
