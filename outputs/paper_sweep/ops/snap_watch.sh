#!/usr/bin/env bash
# Copy each seed's agent.pt + CSVs to /work/runs/paper_snap/<step>/<group>/<run>/ when its metrics.csv reaches a milestone.
S=/work/runs/paper_sweep; O=/work/runs/paper_snap; mkdir -p $O
while true; do
  for d in $S/*/*_seed*/; do
    m=$d/metrics.csv; [ -f $m ] || continue
    last=$(tail -n 1 $m | cut -d, -f1); [[ $last =~ ^[0-9]+$ ]] || continue
    [ $d/agent.pt -nt $m ] || [ $d/agent.pt -ot $m ] && [ ! $d/agent.pt -nt $m ] && continue   # agent written after metrics
    for M in $(seq 100000 100000 3000000); do
      g=$(basename $(dirname $d)); r=$(basename $d); t=$O/$M/$g/$r
      if [ "$last" -eq "$M" ] && [ ! -d $t ]; then
        mkdir -p $t; cp $d/agent.pt $d/metrics.csv $d/train_log.csv $t/; echo "$(date +%T) $M $g/$r" >> $O/LOG
      fi
    done
  done
  sleep 30
done
