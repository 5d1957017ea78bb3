#!/usr/bin/env bash
# ablation.sh [commit=f579f4d]: once the whole sweep has ended (its RPF population split onto both cores by
# split_rpf.sh comes first), three RPF ablations, the first two side by side, then the third, each seeds 0-2,
# experiment=paper otherwise, to 1M steps:
#   prior_third: xavier_normal init (as the sweep) with the prior scaled by beta = 1/3 (agent.prior_scale=0.3333),
#         so the prior is as wide as torch's init gives it (std over members of p(s) 0.28-0.35 -> ~0.10-0.12):
#         does the prior's width, not f's init, decide the waits? (run 1: torch init waited in none of 3 seeds)
#   loop: the old simulator's loop, 4 environments x 25 steps per collection with frozen weights, then 100
#         updates (training.num_envs=4 training.steps_per_collect=25), instead of Algorithm 1's 1 step + 1 update.
#   egreedy: epsilon-greedy exploration (1 -> 0.05) instead of Thompson sampling of a member per episode.
# Re-running resumes each from its checkpoint (a finished one only re-reads its checkpoint and returns).
C=${1:-f579f4d}; W=/work/frozen/$C; A=/work/runs/ablation
# The sweep has ended when none of its processes runs at two looks 2 min apart: split_rpf.sh stops RPF's population
# and starts its two halves a few seconds later, and one look could fall in between.
running() { pgrep -f "hydra.run.dir=/work/runs/paper_sweep/" >/dev/null; }
while running || { sleep 120; running; }; do sleep 60; done
mkdir -p $A/logs; cd $W
run() {  # name overrides...
  local n=$1; shift
  echo "$(date +%T) start $n" >> $A/logs/LAUNCH
  OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH=$W nice -n 5 /work/main/.venv/bin/python scripts/train.py experiment=paper agent=rpf \
    "$@" "training.seeds=[0,1,2]" training.stop_after_steps=1000000 training.checkpoint_interval=50000 \
    logger.progress_bar=false hydra.run.dir=$A/rpf_${n}_seeds0-1-2 >> $A/logs/rpf_$n.log 2>&1
  echo "$(date +%T) end $n rc $?" >> $A/logs/LAUNCH
}
run prior_third agent.prior_scale=0.3333 &
run loop training.num_envs=4 training.steps_per_collect=25 &
wait
run egreedy agent.exploration=egreedy
