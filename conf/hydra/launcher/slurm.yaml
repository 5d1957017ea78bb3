# Slurm, one job per run of the sweep, through Hydra's submitit launcher (pip install -e ".[slurm]").
#   python scripts/train.py -m experiment=paper seed=0,1,2,3,4 agent=rpf,dqn hydra/launcher=slurm \
#       hydra.launcher.partition=<partition>
# Each job trains one run in its run folder and checkpoints there every training.checkpoint_interval steps;
# submitit's logs and pickles go to <sweep dir>/.submitit/<slurm job id>/.
defaults:
  - submitit_slurm         # the plugin's schema (hydra_plugins.hydra_submitit_launcher.config.SlurmQueueConf)
  - _self_

partition: null            # set hydra.launcher.partition=... (null: the cluster's default partition)
timeout_min: 720           # Slurm --time per job, minutes: a 3M-step RPF run is ~4 h at ~230 steps/s
cpus_per_task: ${training.num_threads}   # one core per torch thread (the collector steps in-process)
mem_gb: 8                  # the paper's 500k-transition replay memory and its checkpoint fit in ~1 GB
# Preemption: Slurm signals the job, submitit requeues it (scontrol requeue) and the re-run job resumes
# from the run folder's checkpoint (training.resume=true). Timeouts: USR2 signal_delay_s before --time,
# requeued the same way at most max_num_timeout times.
signal_delay_s: 120        # seconds between the USR2 warning and Slurm's --time limit
max_num_timeout: 3         # requeues after a timeout (preemptions are requeued regardless)
additional_parameters:
  requeue: true            # sbatch --requeue: Slurm may requeue the job on preemption or node failure
