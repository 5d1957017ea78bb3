"""Claim 3 across RPF's late snapshots: in-distribution collisions in the fixed 100 test episodes x 5 seeds
without the criterion, with c_v^safe = 0.2 and with the suggested value, per evaluated step, and what the
plain (ungated) policy did in each episode the gated one collided in (``gated_collisions`` of the evaluations).

    python outputs/paper_sweep/gated_spread.py outputs/paper_sweep/2M/evaluations outputs/paper_sweep/run3/late/* \
        outputs/paper/evaluations

Each argument is a folder of ``rpf_seed<s>.json`` evaluations (``scripts/reproduce.py evaluate``) of one step.
"""
import json
import sys
from collections import Counter
from pathlib import Path

POLICIES = {"greedy": "none", "gated": "0.2", "gated_suggested": "suggested"}
total, causes = Counter(), Counter()
for folder in sys.argv[1:]:
    files = sorted(Path(folder).glob("rpf_seed*.json"))
    if not files:
        sys.exit(f"no rpf_seed<s>.json in {folder}")
    runs = [json.loads(f.read_text()) for f in files]
    steps = {d["step"] for d in runs}
    if len(steps) != 1:
        sys.exit(f"{folder}: evaluations of several steps {sorted(steps)}")
    cells, plain = [], Counter(r["plain_outcome"] for d in runs for r in d["gated_collisions"]["gated"])
    for policy, name in POLICIES.items():
        per_seed = [round(d["in_distribution"][policy]["collision_rate"] * d["num_episodes"]) for d in runs]
        total[name] += sum(per_seed)
        cells.append(f"{name} {sum(per_seed)} {per_seed}")
    causes.update(plain)
    episodes = sum(d["num_episodes"] for d in runs)
    print(f"{steps.pop() / 1e6:.1f}M ({len(runs)} seeds, {episodes} episodes): " + ", ".join(cells)
          + f"; at 0.2 the plain policy in those episodes: {dict(sorted(plain.items()))}")
print(f"all: collisions {dict(total)}; at 0.2 the plain policy in those episodes: {dict(sorted(causes.items()))}")
