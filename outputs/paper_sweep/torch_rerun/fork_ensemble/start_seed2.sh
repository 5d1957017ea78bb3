#!/bin/bash
# the ensemble-target fork of RPF seed 2 from its 3M checkpoint (run 3), once the seeds 3-4 fork has ended; also its resume
while pgrep -f "hydra.run.dir=/work/runs/fork_ens/rpf_seeds3-4$" >/dev/null; do sleep 20; done
pgrep -f "hydra.run.dir=/work/runs/fork_ens/rpf_seed2$" >/dev/null && { echo already running; exit; }
cd /work/runs/code_8d47526 && date && PYTHONPATH=$PWD OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 exec nice -n 5 /work/main/.venv/bin/python scripts/train.py experiment=paper agent=rpf "training.seeds=[2]" training.checkpoint_interval=10000 agent.target_action=ensemble training.total_steps=3500000 "training.snapshot_steps=[3100000,3200000,3300000,3400000,3500000]" training.fork_from=/work/runs/full/rpf_seeds0-1-2-3-4 hydra.run.dir=/work/runs/fork_ens/rpf_seed2
