#!/bin/bash
# The full re-run (issue 30 item 4): 3M steps x seeds 0-4 x RPF and DQN on the defaults of commit 8d47526
# (agent.network.init=torch, training.fused_adam=true), from a frozen worktree of that commit, outside the work tree.
# Run 2 (start): one population of 5 seeds per method, one per core, RPF split once DQN had ended. Run 3
# (start-rpf, also its resume): RPF alone as seeds 0-2 and 3-4 from step 0; DQN (start-dqn) on the cores RPF frees.
# (RUNS, CODE, REPO, PY, SNAP, CKPT and EXTRA, more overrides, may be set in the environment: a tiny trial of this script)
#   bash run.sh start   # start, or resume from each run's newest checkpoint (training.resume=true)
#   bash run.sh sync    # copy each seed's metrics.csv, train_log.csv, kept agents' evaluations (and, once its run has
#                       # ended, its final agent, agents/RUN/SEED.pt; until then its newest kept agent,
#                       # kept_agents/SEED.pt) here; remake table.md
#   bash run.sh status  # each run's progress line and its seeds' last evaluation step
#   bash run.sh restore # a new machine: each ended run's folder rebuilt from the final agents sync keeps in agents/
#   bash run.sh evaluate-loop &  # evaluate each kept agent (reproduce.py evaluate --milestone) as it appears
#   bash run.sh milestone STEP   # the milestone's claims table, summary, figures, fallback, calibration here
#   bash run.sh start-rpf  # run 3: RPF alone, split into seeds 0-2 and 3-4 from the start (a run that has ended is
#                          # not restarted); start-dqn [SEEDS]: DQN's population of SEEDS (default 0,1,2,3,4),
#                          # on the core that a run that has ended frees (run 3: 3,4, then 0,1, then 2)
#   bash run.sh after RUN SEEDS &  # wait for the run folder RUN (e.g. rpf_seeds0-1-2-3-4) to stop; if all its seeds
#                                  # are at the last kept step, start-dqn SEEDS (run it from a copy, as evaluate-loop)
#   bash run.sh finalize  # once all ten runs are at 3M: FINALIZE.md's mechanical steps (the 3M milestone, the old
#                         # outputs/paper kept as outputs/paper_sweep/xavier_normal_3M, the new outputs/paper and its
#                         # analyses); the README's, the links and the tests are left to do by hand (it says which)
#   bash run.sh split   # once DQN has ended: stop RPF just after its next checkpoint and go on as seeds 0-2 and
#                       # 3-4 side by side (README "Populations"; bit for bit the population, tested)
set -e
COMMIT=8d47526
RUNS=${RUNS:-/work/runs/full}
CODE=${CODE:-/work/runs/code_$COMMIT}
HERE=$(cd "$(dirname "$0")" && pwd)
REPO=${REPO:-$(git -C "$HERE" rev-parse --show-toplevel)}
PY=${PY:-$REPO/.venv/bin/python}
SNAP=${SNAP:-'[500000,1000000,1500000,2000000,2100000,2200000,2300000,2400000,2500000,2600000,2700000,2800000,2900000,3000000]'}
LAST=$(echo "$SNAP" | tr -d '[]' | tr ',' '\n' | tail -n 1)  # the last kept step: the end of the run
LAST_CKPT=$(printf 'step_%012d' "$LAST")  # its checkpoint's name, as a run's checkpoint/LATEST gives it
NAMES=$(for d in "$RUNS"/*_seeds*/; do if test -d "$d"; then basename "$d"; fi; done)  # every run folder (a population each)

start() {  # name agent seeds
  name=$1; agent=$2; seeds=$3
  if pgrep -f "hydra.run.dir=$RUNS/$name\$" >/dev/null; then echo "$name already running"; return; fi
  if at_end "$name"; then echo "$name has ended (its checkpoints are at step $LAST)"; return; fi
  mkdir -p "$RUNS/$name"
  (cd "$CODE" && PYTHONPATH=$CODE OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 nohup nice -n 5 "$PY" scripts/train.py \
    experiment=paper agent=$agent "training.seeds=[$seeds]" training.checkpoint_interval=${CKPT:-10000} \
    "training.snapshot_steps=$SNAP" $EXTRA hydra.run.dir=$RUNS/$name >> "$RUNS/$name.log" 2>&1 &)
  echo "started $name (seeds $seeds)"
}

latest() {  # the newest checkpoint of every seed folder given, if they all agree, else nothing
  cat "${@/%//checkpoint/LATEST}" 2>/dev/null | sort -u | awk 'END { if (NR == 1) print }'
}

at_end() {  # name: every seed folder of the run folder has its newest checkpoint at the last kept step
  local seeds_in=("$RUNS/$1"/*_seed*)
  [ -d "${seeds_in[0]}" ] && [ "$(latest "${seeds_in[@]}")" = "$LAST_CKPT" ]
}

case "$1" in
  start)
    test -d "$CODE" || git -C "$REPO" worktree add --detach "$CODE" $COMMIT
    if test -d "$RUNS/rpf_seeds3-4"; then
      start rpf_seeds0-1-2-3-4 rpf 0,1,2; start rpf_seeds3-4 rpf 3,4
    else
      start rpf_seeds0-1-2-3-4 rpf 0,1,2,3,4
    fi
    test -f "$RUNS/dqn_seeds0-1-2-3-4/dqn_seed4/snapshots/$LAST/agent.pt" || start dqn_seeds0-1-2-3-4 dqn 0,1,2,3,4 ;;
  start-rpf)  # run 3: RPF alone, as seeds 0-2 and 3-4 on the two cores from step 0 (DQN afterwards, or run 2's)
    test -d "$CODE" || git -C "$REPO" worktree add --detach "$CODE" $COMMIT
    mkdir -p "$RUNS/rpf_seeds3-4"
    start rpf_seeds0-1-2-3-4 rpf 0,1,2; start rpf_seeds3-4 rpf 3,4 ;;
  start-dqn)  # run 3: DQN, a population of the seeds given (default 0,1,2,3,4) on a free core, also its resume
    seeds=${2:-0,1,2,3,4}
    test -d "$CODE" || git -C "$REPO" worktree add --detach "$CODE" $COMMIT
    start "dqn_seeds${seeds//,/-}" dqn "$seeds" ;;
  after)  # RUN SEEDS: start-dqn SEEDS on the core that RUN frees once it has ended at the last kept step
    run=$2; seeds=$3
    test -n "$seeds" || { echo "usage: bash run.sh after RUN SEEDS"; exit 2; }
    while pgrep -f "hydra.run.dir=$RUNS/$run\$" >/dev/null; do sleep 30; done
    if at_end "$run"; then date; bash "$0" start-dqn "$seeds"
    else echo "$run stopped before step $LAST: $(latest "$RUNS/$run"/*_seed*)"; exit 1; fi ;;
  sync)
    for name in $NAMES; do
      ended=false; if at_end "$name"; then ended=true; fi
      for d in "$RUNS/$name"/*_seed*/; do
        test -d "$d" || continue  # a run just started: no seed folder yet
        s=$(basename "$d"); mkdir -p "$HERE/$s"
        for f in metrics.csv train_log.csv; do test -f "$d/$f" && cp "$d/$f" "$HERE/$s/"; done
        for e in "$d"/snapshots/*/evaluation.json; do  # each kept agent's evaluation, so that a lost machine keeps it
          test -f "$e" || continue; k=$(basename "$(dirname "$e")"); mkdir -p "$HERE/$s/evaluations"
          cp "$e" "$HERE/$s/evaluations/$k.json"
        done
        if $ended; then  # a run that has ended: its seeds' final agents too (restore rebuilds the run from them)
          mkdir -p "$HERE/agents/$name"; cp "$d/agent.pt" "$HERE/agents/$name/$s.pt"; rm -f "$HERE/kept_agents/$s.pt"
        else  # one still going: its newest kept agent (32 KB for DQN), evaluable if the machine is lost
          k=$(ls -d "$d"/snapshots/*/ 2>/dev/null | sort -V | tail -n 1)
          if test -n "$k" && test -f "$k/agent.pt"; then mkdir -p "$HERE/kept_agents"; cp "$k/agent.pt" "$HERE/kept_agents/$s.pt"; fi
        fi
      done
    done
    (cd "$HERE" && "$PY" table.py > /dev/null) ;;
  restore)  # a new machine: rebuild each ended run's folder in RUNS from the agents sync kept (agents/RUN/SEED.pt),
    # enough for start/after (the checkpoint's LATEST names the last step) and finalize (agent, metrics, the last
    # kept agent's evaluation, also as the final agent's, so that evaluate does not redo it on another CPU); a seed
    # folder already there is left alone
    for a in "$HERE"/agents/*/*.pt; do
      test -f "$a" || continue
      name=$(basename "$(dirname "$a")"); s=$(basename "$a" .pt); d=$RUNS/$name/$s
      if test -e "$d"; then echo "$d is there: left alone"; continue; fi
      mkdir -p "$d/checkpoint" "$d/snapshots/$LAST"
      cp "$a" "$d/agent.pt"; cp "$a" "$d/snapshots/$LAST/agent.pt"
      for f in metrics.csv train_log.csv; do cp "$HERE/$s/$f" "$d/"; done
      if test -f "$HERE/$s/evaluations/$LAST.json"; then  # the last kept agent is the final one: its evaluation is both
        cp "$HERE/$s/evaluations/$LAST.json" "$d/snapshots/$LAST/evaluation.json"; cp "$HERE/$s/evaluations/$LAST.json" "$d/evaluation.json"
      fi
      echo "$LAST_CKPT" > "$d/checkpoint/LATEST"
      echo "restored $d from $a"
    done ;;
  status)
    for name in $NAMES; do
      printf '%s: ' "$name"; tail -c 3000 "$RUNS/$name.log" 2>/dev/null | tr '\r' '\n' | grep -a 'step/s' | tail -n 1 | cut -c1-100
      for d in "$RUNS/$name"/*_seed*/; do
        test -f "$d/metrics.csv" || continue
        printf '  %s last evaluation %s\n' "$(basename "$d")" "$(tail -n 1 "$d/metrics.csv" | cut -d, -f1)"
      done
    done ;;
  split)
    pop=$RUNS/rpf_seeds0-1-2-3-4
    pgrep -f "hydra.run.dir=$RUNS/dqn_seeds0-1-2-3-4\$" >/dev/null && { echo "DQN still runs: split once it has ended"; exit 1; }
    test -d "$pop/rpf_seed4" || { echo "already split"; exit 1; }
    seeds=("$pop"/rpf_seed{0,1,2,3,4})
    was=$(latest "${seeds[@]}")
    until now=$(latest "${seeds[@]}") && [ -n "$now" ] && [ "$now" != "$was" ]; do sleep 5; done
    pkill -f "hydra.run.dir=$pop\$" || true
    while pgrep -f "hydra.run.dir=$pop\$" >/dev/null; do sleep 1; done
    mkdir -p "$RUNS/rpf_seeds3-4" && mv "$pop/rpf_seed3" "$pop/rpf_seed4" "$RUNS/rpf_seeds3-4/"
    start rpf_seeds0-1-2-3-4 rpf 0,1,2; start rpf_seeds3-4 rpf 3,4
    echo "split at $(cat "$RUNS/rpf_seeds3-4/rpf_seed4/checkpoint/LATEST")" ;;
  evaluate-loop)  # in the background beside the runs, at a lower priority; stops when every kept step is evaluated
    cd "$REPO"
    while :; do
      left=0; all=$(ls -d "$RUNS"/*/*_seed*/ | wc -l)  # the seeds there are: 10, or fewer while run 3's DQN waits
      for step in $(echo "$SNAP" | tr -d '[]' | tr ',' ' '); do
        n=$(ls "$RUNS"/*/*_seed*/snapshots/$step/agent.pt 2>/dev/null | wc -l)
        e=$(ls "$RUNS"/*/*_seed*/snapshots/$step/evaluation.json 2>/dev/null | wc -l)
        if [ "$e" -lt "$n" ]; then  # a kept agent not yet evaluated (evaluate skips those that are)
          OMP_NUM_THREADS=1 nice -n 10 "$PY" scripts/reproduce.py evaluate --sweep-dir "$RUNS" --milestone $step
        fi
        [ "$e" -lt "$all" ] && left=1
      done
      [ $left -eq 0 ] && break
      sleep 600
    done ;;
  milestone)
    step=$2; out=$HERE/milestones/$step
    cd "$REPO"
    "$PY" scripts/reproduce.py evaluate --sweep-dir "$RUNS" --milestone $step
    "$PY" scripts/reproduce.py summarize --sweep-dir "$RUNS" --milestone $step --out "$HERE"
    if ls -d "$RUNS"/dqn_*/dqn_seed*/ > /dev/null 2>&1; then "$PY" scripts/reproduce.py report --out "$out"
    else echo "no claims table at $step: it needs DQN's agents too (run 3's RPF runs alone)"; fi
    "$PY" scripts/reproduce.py fallback "$RUNS" --milestone $step > "$out/fallback.txt"
    "$PY" scripts/reproduce.py calibration "$RUNS" --milestone $step --json "$out/calibration.json" > "$out/calibration.txt"
    "$PY" "$HERE/goal_actions.py" "$RUNS"/*/*_seed*/snapshots/$step/agent.pt > "$out/goal_actions.txt" ;;
  finalize)
    cd "$REPO"
    for name in $NAMES; do at_end "$name" || { echo "$name is not at $LAST"; exit 1; }; done
    [ "$(ls -d "$RUNS"/*/*_seed*/ | wc -l)" -eq 10 ] || { echo "not ten seed folders in $RUNS"; exit 1; }
    bash "$0" sync
    test -f "$HERE/milestones/$LAST/claims.md" || bash "$0" milestone $LAST
    old=outputs/paper_sweep/xavier_normal_3M
    if ! test -d $old; then  # the xavier_normal sweep's 3M results, kept; benchmarks.md stays in outputs/paper
      git mv outputs/paper $old && mkdir -p outputs/paper && git mv $old/benchmarks.md outputs/paper/
      "$PY" "$HERE/relink.py" outputs/paper $old --stayed benchmarks.md  # its links, one folder deeper now
    fi
    "$PY" scripts/reproduce.py evaluate --sweep-dir "$RUNS" --min-step $LAST
    "$PY" scripts/reproduce.py summarize --sweep-dir "$RUNS" --out outputs/paper --min-step $LAST --final-only
    mkdir -p outputs/paper/evaluations  # each seed's final evaluation, as the old folder's (claim 3's fallback reads it)
    for d in "$RUNS"/*/*_seed*/; do cp "$d/evaluation.json" "outputs/paper/evaluations/$(basename "$d").json"; done
    "$PY" scripts/reproduce.py report --out outputs/paper --beside "xavier_normal=$old"
    "$PY" scripts/reproduce.py stop-rule "$RUNS" --json outputs/paper/stop_point.json > outputs/paper/stop_point.txt
    "$PY" scripts/reproduce.py fallback outputs/paper/evaluations > outputs/paper/fallback.txt
    "$PY" scripts/reproduce.py calibration "$RUNS" --json outputs/paper/calibration.json > outputs/paper/calibration.txt
    "$PY" "$HERE/goal_actions.py" "$RUNS"/*/*_seed*/agent.pt > outputs/paper/goal_actions.txt
    echo "left to do by hand (FINALIZE.md 4-6): outputs/paper/README.md, the README claims table, the links into"
    echo "the old folder (grep -rn 'outputs/paper/' README.md outputs rpf_torchrl tests), make test" ;;
  *) echo "usage: bash run.sh start|start-rpf|start-dqn|after RUN SEEDS|sync|restore|status|evaluate-loop|milestone STEP|finalize"; exit 2 ;;
esac
