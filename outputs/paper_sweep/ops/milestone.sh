#!/usr/bin/env bash
# milestone.sh <step> <label>: evaluate the snapshot agents at <step> (those not yet evaluated there) and, once
# both methods are in, summarise into outputs/paper_sweep/run3/<label> (else copy the evaluations and curves only)
set -e
STEP=$1; L=$2; E=/work/runs/milestone_eval/$L; O=/work/main/outputs/paper_sweep/run3/$L
mkdir -p $E
for d in /work/runs/paper_snap/$STEP/*/*_seed*/; do r=$(basename $d); [ -e $E/$r ] || { mkdir -p $E/$r; cp $d/* $E/$r/; }; done
cd /work/main
OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python scripts/reproduce.py evaluate --sweep-dir $E --min-step $STEP
mkdir -p $O/evaluations
if ls $E | grep -q rpf && ls $E | grep -q dqn; then
  OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python scripts/reproduce.py summarize --sweep-dir $E --out $O --min-step $STEP
  OMP_NUM_THREADS=1 nice -n 5 .venv/bin/python scripts/reproduce.py report --out $O
  rm -rf $O/agents   # the shipped agents come with the final 3M results only
else
  for d in $E/*_seed*/; do cp $d/metrics.csv $O/metrics_$(basename $d).csv; done
fi
for d in $E/*_seed*/; do cp $d/evaluation.json $O/evaluations/$(basename $d).json; done
echo "$(date +%T) milestone $L done" >> /work/runs/paper_snap/LOG
