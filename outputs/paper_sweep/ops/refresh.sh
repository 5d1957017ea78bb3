#!/usr/bin/env bash
# refresh.sh: copy run 3's evaluations so far into outputs/paper_sweep/run3/progress/ and put compare_runs.py's
# tables into run3/README.md, between its "<!-- tables -->" and "<!-- /tables -->" lines. Commit after reading.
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
echo "run 3 to $(tail -n 1 $P/metrics_rpf_seed0.csv | cut -d, -f1) (RPF), $(tail -n 1 $P/metrics_dqn_seed0.csv | cut -d, -f1) (DQN)"
