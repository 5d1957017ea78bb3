#!/bin/bash
# Run 2 of the full re-run (issue 30 item 4): 3M steps x seeds 0-4 x RPF and DQN on the defaults of commit
# 8d47526 (agent.network.init=torch, training.fused_adam=true), one population of 5 seeds per method, one per core,
# from a frozen worktree of that commit, outside the work tree.
#   bash run.sh start   # start, or resume from each run's newest checkpoint (training.resume=true)
#   bash run.sh sync    # copy each seed's metrics.csv and train_log.csv here, then remake table.md
#   bash run.sh status  # each run's progress line and its seeds' last evaluation step
set -e
COMMIT=8d47526
RUNS=${RUNS:-/work/runs/full}
CODE=${CODE:-/work/runs/code_$COMMIT}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=$(git -C "$HERE" rev-parse --show-toplevel)
PY=${PY:-$REPO/.venv/bin/python}
SNAP='[500000,1000000,1500000,2000000,2100000,2200000,2300000,2400000,2500000,2600000,2700000,2800000,2900000,3000000]'
NAMES="rpf_seeds0-1-2-3-4 dqn_seeds0-1-2-3-4"

start() {  # name agent
  name=$1; agent=$2
  if pgrep -f "hydra.run.dir=$RUNS/$name\$" >/dev/null; then echo "$name already running"; return; fi
  mkdir -p "$RUNS/$name"
  (cd "$CODE" && PYTHONPATH=$CODE OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 nohup nice -n 5 "$PY" scripts/train.py \
    experiment=paper agent=$agent 'training.seeds=[0,1,2,3,4]' training.checkpoint_interval=10000 \
    "training.snapshot_steps=$SNAP" hydra.run.dir=$RUNS/$name >> "$RUNS/$name.log" 2>&1 &)
  echo "started $name"
}

case "$1" in
  start)
    test -d "$CODE" || git -C "$REPO" worktree add --detach "$CODE" $COMMIT
    start rpf_seeds0-1-2-3-4 rpf
    start dqn_seeds0-1-2-3-4 dqn ;;
  sync)
    for name in $NAMES; do
      for d in "$RUNS/$name"/*_seed*/; do
        s=$(basename "$d"); mkdir -p "$HERE/$s"
        for f in metrics.csv train_log.csv; do test -f "$d/$f" && cp "$d/$f" "$HERE/$s/"; done
      done
    done
    (cd "$HERE" && "$PY" table.py > /dev/null) ;;
  status)
    for name in $NAMES; do
      printf '%s: ' "$name"; tail -c 3000 "$RUNS/$name.log" | tr '\r' '\n' | grep 'step/s' | tail -n 1 | cut -c1-100
      for d in "$RUNS/$name"/*_seed*/; do
        printf '  %s last evaluation %s\n' "$(basename "$d")" "$(tail -n 1 "$d/metrics.csv" | cut -d, -f1)"
      done
    done ;;
  *) echo "usage: bash run.sh start|sync|status"; exit 2 ;;
esac
