#!/usr/bin/env bash
# split_rpf.sh [commit=f579f4d]: once DQN's population has ended, move RPF's population onto both cores: right
# after its next checkpoint, stop it, move seeds 3 and 4 into rpf_seeds3-4/, and resume [0,1,2] and [3,4] side
# by side (a regrouped population finishes its seeds bit for bit: tests/test_population.py). Measured on the
# rerun's machine (nice 0 against the sweep's nice 5): a population step costs ~10.3 + 2.9 S ms (S = 1, 2, 5:
# 13.2, 15.7, 25 ms), so [0,1,2] and [3,4] take ~19 and ~16 ms per step where the five took ~25.
# SWEEP_DIR and SWEEP_SH (the sweep folder, the script that resumes RPF) can be set for a dry run.
set -u
C=${1:-f579f4d}; S=${SWEEP_DIR:-/work/runs/paper_sweep}; P=$S/rpf_seeds0-1-2-3-4; Q=$S/rpf_seeds3-4
SWEEP_SH=${SWEEP_SH:-$(dirname "$(readlink -f "$0")")/sweep.sh}
[ -d $Q ] && { echo "already split"; exit 0; }
while pgrep -f "hydra.run.dir=$S/dqn_seeds" >/dev/null; do sleep 60; done
pid=$(pgrep -f "hydra.run.dir=$P( |\$)" | head -1)
[ -n "$pid" ] || { echo "RPF's population is not running"; exit 1; }
last=$(cat $P/rpf_seed4/checkpoint/LATEST 2>/dev/null)
while [ "$(cat $P/rpf_seed4/checkpoint/LATEST 2>/dev/null)" = "$last" ]; do sleep 20; done
step=$(cat $P/rpf_seed4/checkpoint/LATEST)
for s in 0 1 2 3; do [ "$(cat $P/rpf_seed$s/checkpoint/LATEST)" = "$step" ] || { echo "seed $s not at $step"; exit 1; }; done
kill $pid; while kill -0 $pid 2>/dev/null; do sleep 2; done
mkdir -p $Q $S/logs && mv $P/rpf_seed3 $P/rpf_seed4 $Q/
echo "$(date +%T) split RPF at $step" >> $S/logs/LAUNCH
bash $SWEEP_SH $C rpf
