"""What the replay memory of each run's latest checkpoint holds: the share of transitions from standing to
standing (the ego below 1 m/s before and after the decision), their mean reward, and the actions taken there.
The observation's speed scale is the run's own (from the ``agent.pt`` beside its checkpoint).

    OMP_NUM_THREADS=1 python outputs/paper_sweep/replay_standing.py /work/runs/paper_sweep
"""
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

from rpf_torchrl.envs.intersection import ACTION_NAMES, N_ACTIONS, OBS_FEATURES
from rpf_torchrl.evaluation import load_agent

SPEED = OBS_FEATURES.index("v_e")
torch.set_num_threads(1)
for latest in sorted(Path(sys.argv[1]).rglob("checkpoint/LATEST")):
    step = latest.read_text().strip()
    scale = load_agent(latest.parent.parent / "agent.pt")[1].env.obs_speed_scale
    td = TensorDict.load_memmap(latest.parent / step / "replay" / "storage")
    standing = (td["observation"][:, SPEED] * scale < 1.0) & (td["next", "observation"][:, SPEED] * scale < 1.0)
    actions = torch.bincount(td["action"][standing], minlength=N_ACTIONS)[:N_ACTIONS]
    share = ", ".join(f"{ACTION_NAMES[a]} {int(n) / max(int(standing.sum()), 1):.2f}" for a, n in enumerate(actions))
    print(f"{latest.parent.parent.name} at {int(step.split('_')[-1]):,}: {td.shape[0]:,} transitions, standing -> "
          f"standing {standing.float().mean():.3f}, mean reward there {td['next', 'reward'].squeeze(-1)[standing].mean():.4f}; "
          f"actions there: {share}", flush=True)
