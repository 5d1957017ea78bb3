#!/usr/bin/env bash
# resume.sh [commit=f579f4d]: start or resume the whole sweep after a session's processes were killed: copy these
# scripts out of the work tree (to /work/notes, so that editing the checkout cannot change a running one), resume
# the populations from their checkpoints (sweep.sh) and start every watcher that is not already running.
# Run from anywhere; a second call while everything runs starts nothing.
set -u
C=${1:-f579f4d}; N=/work/notes; S=/work/runs/paper_sweep
mkdir -p $N /work/runs
[ -x /work/main/.venv/bin/python ] || make -C /work/main setup   # a new machine: the environment first
for f in "$(dirname "$(readlink -f "$0")")"/*.sh; do  # a new file, renamed over the old: a running script keeps its own
  cmp -s "$f" $N/$(basename "$f") || { cp "$f" $N/.tmp.sh && mv $N/.tmp.sh $N/$(basename "$f"); }
done
cd $N
if pgrep -f "hydra.run.dir=$S/" >/dev/null; then
  echo "the sweep is running: not relaunched"
else
  ls $S/*/*_seed*/checkpoint/LATEST >/dev/null 2>&1 || echo "no checkpoint under $S: the sweep starts from zero"
  bash sweep.sh $C   # resumes each population from its checkpoint (a finished one exits at once); none: from zero
fi
start() {  # name command...: start unless a process of that script runs
  pgrep -f "$1" >/dev/null && { echo "$1 already running"; return; }
  nohup "${@:2}" > /work/runs/${1%.sh}.log 2>&1 &
  echo "$1 started (pid $!)"
}
start snap_watch.sh nice -n 19 ./snap_watch.sh
start calib_watch.sh ./calib_watch.sh
start final.sh ./final.sh
start split_rpf.sh ./split_rpf.sh $C
start ablation.sh ./ablation.sh $C
