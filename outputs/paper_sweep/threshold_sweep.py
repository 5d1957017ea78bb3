"""Claim 3 against the threshold: in-distribution collisions of RPF agents on the fixed 100 test episodes
without the criterion and gated at several c_v^safe, with how the plain policy ended each gated collision's
episode and how many episodes used the fallback.

    OMP_NUM_THREADS=1 python outputs/paper_sweep/threshold_sweep.py <out.json> <agent.pt or folder>... \
        [--cv-safe 0.1 0.15 0.2 0.25 0.3]

A folder stands for every ``rpf_seed<s>/agent.pt`` under it (e.g. a snapshot step of ``ops/snap_watch.sh``).
"""
import argparse
import json
from collections import Counter
from pathlib import Path

import torch

from rpf_torchrl.evaluation import TestSet, load_agent, read_agent_file

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("out")
p.add_argument("agents", nargs="+")
p.add_argument("--cv-safe", type=float, nargs="+", default=[0.1, 0.15, 0.2, 0.25, 0.3])
args = p.parse_args()
if any(t <= 0 for t in args.cv_safe):
    p.error(f"--cv-safe must be > 0, got {args.cv_safe}")
torch.set_num_threads(1)
files = []
for a in map(Path, args.agents):
    found = sorted(a.rglob("rpf_seed*/agent.pt")) if a.is_dir() else [a]
    if not found:
        p.error(f"no rpf_seed<s>/agent.pt under {a}")
    files += found
rows = []
for f in files:
    net, cfg = load_agent(f)
    step = int(read_agent_file(f)["step"])
    ts = TestSet(cfg.env, cfg.evaluation)
    plain = ts.run(net)
    row = {"agent": str(f), "step": step, "episodes": len(plain.collision),
           "none": {"collisions": int(plain.collision.sum())}}
    for thr in args.cv_safe:
        eps = ts.run(net, cv_safe=thr)
        acc = eps.collision_account(plain, fallback_decel=cfg.env.fallback_max_decel)
        row[f"{thr:g}"] = {"collisions": int(eps.collision.sum()), "goals": int(eps.goal.sum()),
                           "fallback_episodes": int(eps.fallback_any.sum()),
                           "plain_outcome": dict(Counter(r["plain_outcome"] for r in acc))}
    rows.append(row)
    print(f"{f.parent.name} at {step:,}: none {row['none']['collisions']}, "
          + ", ".join(f"{t:g}: {row[f'{t:g}']['collisions']}" for t in args.cv_safe), flush=True)
Path(args.out).write_text(json.dumps(rows, indent=1))
print(f"\n{len(rows)} agents, {sum(r['episodes'] for r in rows)} test episodes: collisions without the criterion {sum(r['none']['collisions'] for r in rows)}")
for t in args.cv_safe:
    k = f"{t:g}"
    out = Counter()
    for r in rows:
        out.update(r[k]["plain_outcome"])
    print(f"c_v^safe {k}: collisions {sum(r[k]['collisions'] for r in rows)} (plain policy there: {dict(sorted(out.items()))}), "
          f"goals {sum(r[k]['goals'] for r in rows)}, episodes with a_safe {sum(r[k]['fallback_episodes'] for r in rows)}")
