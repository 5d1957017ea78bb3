#!/usr/bin/env bash
# final.sh: once all ten runs have 3M snapshots: evaluate them (milestone 3M, both methods),
# summarise into outputs/paper_sweep/run3/3M and into outputs/paper (with the seed-0 agents), the claims report,
# the stop-point comparison and the value calibration of the 3M agents. Commit after reading them.
set -e
snaps() { ls -d /work/runs/paper_snap/$1/$2_seeds*/$2_seed* 2>/dev/null | wc -l; }  # step agent: its seeds snapshotted there
have() { [ $(snaps $1 $2) -ge 5 ]; }
# RPF's [3,4] half ends about an hour before [0,1,2] (measured after the split: ~70 against ~59 steps/s): evaluate DQN's and
# those two seeds' 3M agents on the core it frees (milestone.sh skips the evaluated ones when it runs again below).
if ! have 3000000 rpf; then
  until have 3000000 dqn && [ $(snaps 3000000 rpf) -ge 2 ]; do sleep 60; done
  $(dirname "$(readlink -f "$0")")/milestone.sh 3000000 3M > /work/runs/paper_snap/milestone_3M_early.log 2>&1 || true  # a failure here leaves it to the call below
fi
until have 3000000 rpf && have 3000000 dqn; do sleep 60; done; sleep 30
$(dirname "$(readlink -f "$0")")/milestone.sh 3000000 3M > /work/runs/paper_snap/milestone_3M.log 2>&1
E=/work/runs/milestone_eval/3M; cd /work/main; PY="nice -n 5 env OMP_NUM_THREADS=1 .venv/bin/python"
rm -rf outputs/paper.old && mv outputs/paper outputs/paper.old && mkdir -p outputs/paper
$PY scripts/reproduce.py summarize --sweep-dir $E --out outputs/paper --min-step 3000000
$PY scripts/reproduce.py report --out outputs/paper
mkdir -p outputs/paper/evaluations; for d in $E/*_seed*/; do cp $d/evaluation.json outputs/paper/evaluations/$(basename $d).json; done
$PY outputs/paper_sweep/stop_point.py $E outputs/paper/stop_point.json > /work/runs/paper_snap/stop_point_3M.log 2>&1
$PY outputs/paper_sweep/calibration.py $E > outputs/paper_sweep/run3/3M/calibration.txt 2>&1
echo "$(date +%T) final done" >> /work/runs/paper_snap/LOG
