"""Value calibration of every agent under a folder (its ``*/agent.pt`` at any depth) or of agent files named
directly: the ensemble's mean Q of the chosen action at each fixed test episode's first decision against
the discounted return the policy then got (:meth:`rpf_torchrl.evaluation.Episodes.value_calibration`), and
the test time-out rate.

    OMP_NUM_THREADS=1 python outputs/paper_sweep/calibration.py /work/runs/paper_snap/1100000
    OMP_NUM_THREADS=1 python outputs/paper_sweep/calibration.py outputs/paper/agents/rpf.pt
"""
import sys
from pathlib import Path

import torch

from rpf_torchrl.evaluation import TestSet, load_agent

torch.set_num_threads(1)
paths = [p for a in map(Path, sys.argv[1:]) for p in ([a] if a.is_file() else sorted(a.rglob("agent.pt")))]
for path in paths:
    net, cfg = load_agent(path)
    eps = TestSet(cfg.env, cfg.evaluation).run(net)
    c = eps.value_calibration(cfg.agent.gamma)
    name = path.parent.name if path.name == "agent.pt" else path
    print(f"{name}: Q at the first decision {c['q0_mean']:.3f}, discounted return {c['return0_mean']:.3f}, "
          f"time-outs {eps.timeout.mean():.2f}", flush=True)
