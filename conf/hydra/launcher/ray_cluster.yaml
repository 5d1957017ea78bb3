# An existing Ray cluster, one Ray task per run of the sweep, through Hydra's Ray launcher
# (pip install -e ".[ray]" on the driver and on every node; `ray start --head` on the head node,
# `ray start --address=<head ip>:6379` on the others):
#   python scripts/train.py -m experiment=paper seed=0,1,2,3,4 agent=rpf,dqn hydra/launcher=ray_cluster \
#       hydra.launcher.ray.init.address=<head ip>:6379 hydra.sweep.dir=/shared/paper_runs
# Workers write the run folders themselves: give hydra.sweep.dir on a filesystem every node shares.
defaults:
  - ray                    # the plugin's schema (hydra_plugins.hydra_ray_launcher._config.RayLauncherConf)
  - _self_

ray:
  init:
    address: auto          # the cluster this machine belongs to; or <head ip>:6379
    # The launcher passes its own 75 MB object store size to ray.init unless one is set, which Ray
    # refuses when it connects to an existing cluster (the cluster's `ray start` sizes it): unset it.
    object_store_memory: null   # the cluster's own (set by `ray start`)
  remote:
    num_cpus: ${training.num_threads}   # CPUs Ray reserves per job: one per torch thread
    max_retries: 3         # a job whose worker or node dies is run again and resumes from its checkpoint
