"""What the goal's own decision is valued at (the decision whose step reaches the goal: its return is 1, and its
training target is exactly 1, a terminal transition): the ensemble's mean Q of the recommended action (the largest
among the available actions) against the second largest and the mean of the other available actions, over the
episodes of the fixed test set that reach the goal. Usage: goal_actions.py <agent.pt> [...]"""
import sys
from pathlib import Path

import numpy as np
import torch

from rpf_torchrl.evaluation import TestSet, load_agent

torch.set_num_threads(1)
for f in sys.argv[1:]:
    net, cfg = load_agent(Path(f))
    seen = []  # per decision: mean over members of Q [N, A] and the available actions [N, A]

    def hook(td):
        q_NA = td["action_value"].mean(-2)
        seen.append((q_NA.clone(), td["action_mask"][..., : q_NA.shape[-1]].clone()))
        return td["action"]

    e = TestSet(cfg.env, cfg.evaluation).run(net, action_hook=hook)
    best, second, others, n_avail = [], [], [], []
    for n in np.flatnonzero(e.goal):
        q_NA, mask_NA = seen[int(e.length[n]) - 1]
        qa = np.sort(q_NA[n][mask_NA[n]].numpy())
        best.append(qa[-1])
        n_avail.append(qa.size)
        if qa.size > 1:
            second.append(qa[-2])
            others.append(qa[:-1].mean())
    best, second, others = map(np.array, (best, second, others))
    print(f"{f}: goal decisions {best.size}, available actions {np.mean(n_avail):.1f}; Q of the recommended "
          f"{best.mean():.4f} (above 1 in {np.mean(best > 1):.2f}), the second largest {second.mean():.4f} "
          f"(above 1 in {np.mean(second > 1):.2f}), the mean of the others {others.mean():.4f}")
