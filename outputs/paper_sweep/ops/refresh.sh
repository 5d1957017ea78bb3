#!/usr/bin/env bash
# refresh.sh: copy run 3's evaluations so far into outputs/paper_sweep/run3/progress/ and put compare_runs.py's
# tables into run3/README.md, between its "<!-- tables -->" and "<!-- /tables -->" lines, and bring the "RPF's to Nk
# steps, DQN's to Mk, at HH:MM UTC" statements of the READMEs to the steps evaluated so far. Commit after reading.
set -eu
cd /work/main; P=outputs/paper_sweep/run3/progress; mkdir -p $P
for d in /work/runs/paper_sweep/*/*_seed*/; do cp $d/metrics.csv $P/metrics_$(basename $d).csv; done
T=$(OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python outputs/paper_sweep/compare_runs.py $P)
TABLES="$T" python3 - outputs/paper_sweep/run3/README.md <<'PY'
import os, sys
p = sys.argv[1]; s = open(p).read()
head, rest = s.split("<!-- tables -->\n", 1)
_, tail = rest.split("<!-- /tables -->\n", 1)
open(p, "w").write(head + "<!-- tables -->\n" + os.environ["TABLES"] + "\n<!-- /tables -->\n" + tail)
PY
R=$(tail -n 1 $P/metrics_rpf_seed0.csv | cut -d, -f1); D=$(tail -n 1 $P/metrics_dqn_seed0.csv | cut -d, -f1)
.venv/bin/python - "$R" "$D" "$(date -u +%H:%M)" README.md outputs/paper_sweep/README.md outputs/paper_sweep/run3/README.md <<'PY'
import re, sys  # the "RPF's to Nk steps, DQN's to Mk, at HH:MM UTC" statements: the steps evaluated so far
from rpf_torchrl.reproduce import steps_label as k  # the milestones' step labels: 800k, 1.35M
r, d, t, *paths = sys.argv[1:]
for p in paths:
    s = open(p).read()
    s2, n = re.subn(r"(RPF's to )\S+( steps, DQN's to )[^,\s]+(,?\s+(?:> )?at )\d\d:\d\d( UTC)",
                lambda m: m[1] + k(int(r)) + m[2] + k(int(d)) + m[3] + t + m[4], s)
    assert n <= 1, f"{p}: {n} statements, not one"  # none once the sweep has ended and the READMEs say so
    open(p, "w").write(s2)
PY
echo "run 3 to $R (RPF), $D (DQN)"
