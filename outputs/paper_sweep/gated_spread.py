"""Claim 3 across RPF's late snapshots: in-distribution collisions in the fixed 100 test episodes x 5 seeds
without the criterion, with c_v^safe = 0.2 and with the suggested value, per evaluated step, and what the
plain (ungated) policy did in each episode the gated one collided in (``gated_collisions`` of the evaluations).

    python outputs/paper_sweep/gated_spread.py outputs/paper_sweep/2M/evaluations outputs/paper_sweep/run3/late/* \
        outputs/paper/evaluations

Each argument is a folder of ``rpf_seed<s>.json`` evaluations (``scripts/reproduce.py evaluate``) of one step.
"""
import json
import statistics
import sys
from collections import Counter
from pathlib import Path

POLICIES = {"greedy": "none", "gated": "0.2", "gated_suggested": "suggested"}
DECISION_S = 0.25  # a decision every 0.25 s (4 per simulated second)
total, causes, all_warned = Counter(), Counter(), []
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
    # how long before each of the plain policy's collisions the chosen action's c_v has been above 0.2 (the
    # trailing run of such decisions, 0.25 s each; 0: not at the last decision)
    warned = sorted(next((n for n, cv in enumerate(reversed(ep)) if cv <= 0.2), len(ep)) * DECISION_S
                    for d in runs for ep in d["cv_before_collision"])
    all_warned += warned
    print(f"{steps.pop() / 1e6:.1f}M ({len(runs)} seeds, {episodes} episodes): " + ", ".join(cells)
          + f"; at 0.2 the plain policy in those episodes: {dict(sorted(plain.items()))}; the plain policy's "
          f"collisions: c_v above 0.2 for the last {', '.join(f'{w:g}' for w in warned)} s")
print(f"all: collisions {dict(total)}; at 0.2 the plain policy in those episodes: {dict(sorted(causes.items()))}; "
      f"the plain policy's {len(all_warned)} collisions: c_v above 0.2 for the last "
      f"{statistics.median(all_warned) if all_warned else float('nan'):g} s (median), never in "
      f"{sum(w == 0 for w in all_warned)}, 1.5 s or more in {sum(w >= 1.5 for w in all_warned)}")
