#!/usr/bin/env bash
# calibration (Q at the first decision vs discounted return; test time-outs) of each RPF snapshot step as it completes:
# 1.3M (a check against run 1's table in ../README.md, which run 3 repeats bit for bit), then 2.8M-3M (beyond it)
O=/work/runs/paper_snap
while true; do
  for M in 1300000 $(seq 2800000 100000 3000000); do
    f=$O/$M/calibration_rpf.txt
    if [ ! -e $f ] && [ $(ls -d $O/$M/rpf_seeds*/rpf_seed* 2>/dev/null | wc -l) -ge 5 ]; then
      cd /work/main && OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python outputs/paper_sweep/calibration.py $O/$M/rpf_seeds* > $f.tmp 2>&1 && mv $f.tmp $f
    fi
  done
  sleep 120
done
