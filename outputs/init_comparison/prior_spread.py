"""The prior's spread across members (std over the K = 10 members of p(s, a), averaged over states and
actions) on 10 000 simulator states (1 000 environments x 10 random legal decisions), for each init.

    OMP_NUM_THREADS=1 python outputs/init_comparison/prior_spread.py
"""
import torch
from rpf_torchrl.envs import IntersectionEnv
from rpf_torchrl.modules import EnsembleQNetwork
torch.set_num_threads(1)
env = IntersectionEnv(batch_size=[1000]); env.set_seed(7)
td = env.reset(); obs = []
for t in range(10):
    obs.append(td["observation"].clone())
    m = td["action_mask"]; a = torch.multinomial(m.float(), 1).squeeze(-1)
    td["action"] = a
    _, td = env.step_and_maybe_reset(td)
obs = torch.cat(obs)  # 10 000 states
for init in ("torch", "xavier_normal"):
    vals = []
    for seed in range(3):
        torch.manual_seed(seed)
        net = EnsembleQNetwork(num_members=10, prior_scale=1.0, init=init)
        p = net.prior_values(obs)  # [N, K, A]
        vals.append(p.std(dim=1, unbiased=False).mean().item())
    print(init, obs.shape[0], "states: std over members of p(s,a), mean over states and actions, seeds 0-2:", [round(v, 3) for v in vals])
