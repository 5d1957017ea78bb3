#!/usr/bin/env bash
# The paper sweep (issue 14) from a frozen worktree; running it again resumes each population from its checkpoint.
# One RPF population of seeds 0-4 and one DQN population of seeds 0-4, side by side (one core each), nice 5;
# once split_rpf.sh has split RPF's population (rpf_seeds3-4/ exists), RPF resumes as [0,1,2] and [3,4].
set -u
C=${1:-f579f4d}; AGENTS=${2:-"rpf dqn"}
# Checkpoint interval: set when a sweep starts and kept for its resumes (f579f4d's trainer refuses a change; main
# allows one since 993f714). 10k steps since the 2026-12-17 12:00 UTC restart (50k before): a session's end loses <= 10k.
CKPT=${CKPT:-10000}
W=/work/frozen/$C
[ -d $W ] || git -C /work/main worktree add $W $C
S=/work/runs/paper_sweep
PY=/work/main/.venv/bin/python
mkdir -p $S/logs; echo $C > $S/COMMIT
cd $W
launch() {  # agent seeds-list dirname nice
  OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONPATH=$W nohup nice -n $4 $PY scripts/train.py experiment=paper agent=$1 \
    "training.seeds=[$2]" training.checkpoint_interval=$CKPT logger.progress_bar=false \
    hydra.run.dir=$S/$3 >> $S/logs/$3.log 2>&1 &
  echo "$3 pid $!"
}
for a in $AGENTS; do
  if [ $a = rpf ] && [ -d $S/rpf_seeds3-4 ]; then  # split onto both cores by split_rpf.sh
    launch rpf 0,1,2 rpf_seeds0-1-2-3-4 5; launch rpf 3,4 rpf_seeds3-4 5
  else
    launch $a 0,1,2,3,4 ${a}_seeds0-1-2-3-4 5
  fi
done
