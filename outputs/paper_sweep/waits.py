"""Where and why the RPF agents of a folder wait until their test episodes time out.

For every RPF ``agent.pt`` under the folder (any depth), on the fixed 100 test episodes:

* where the time-outs end: the ego standing before the stop point of an occupied crossing, past it, or with
  no occupied crossing ahead (``Episodes.ego_gap_TN`` at the last decision), and the actions of their last 20
  decisions;
* c_v and the ensemble's mean Q of the recommended action for the decisions taken standing (< 1 m/s) in the
  episodes that time out, standing elsewhere, and moving (any Q above 1 is an overestimate: no policy can
  collect more than the goal's reward 1);
* two probes of the policy: 5% random actions at test time (each decision replaced with probability 0.05 by
  a uniformly random legal one, seeded), and taking way for the rest of the episode once the ego has stood
  for 10 decisions in a row.

The probes are ``TestSet.run``'s ``action_hook``: they replace the played actions; nothing else changes.

    OMP_NUM_THREADS=1 python outputs/paper_sweep/waits.py /work/runs/paper_snap/1200000
"""
import collections
import sys
from pathlib import Path

import numpy as np
import torch

import rpf_torchrl.evaluation as ev
from rpf_torchrl.envs.intersection import ACTION_NAMES, N_ACTIONS, OBS_FEATURES

STANDING = 1.0  # m/s
SPEED = OBS_FEATURES.index("v_e")


def random_actions(eps, seed=123):
    g = torch.Generator().manual_seed(seed)

    def hook(td):
        legal = td["action_mask"][..., :N_ACTIONS].float()
        rnd = torch.multinomial(legal, 1, generator=g).squeeze(-1)
        return torch.where(torch.rand(legal.shape[0], generator=g) < eps, rnd, td["action"])

    return hook


def take_way_after(n, speed_scale):
    state = {}

    def hook(td):
        standing = td["observation"][..., SPEED] * speed_scale < STANDING
        count = state.get("count", torch.zeros_like(td["action"]))
        state["count"] = torch.where(standing, count + 1, torch.zeros_like(count))
        state["go"] = state.get("go", torch.zeros_like(standing)) | (state["count"] >= n)
        return torch.where(state["go"], torch.zeros_like(td["action"]), td["action"])

    return hook


def rates(e):
    return f"success {e.goal.mean():.2f}, time-outs {e.timeout.mean():.2f}, collisions {e.collision.mean():.2f}"


torch.set_num_threads(1)
for path in sorted(p for p in Path(sys.argv[1]).rglob("agent.pt") if "rpf" in p.parent.name):
    net, cfg = ev.load_agent(path)
    ts = ev.TestSet(cfg.env, cfg.evaluation)
    e = ts.run(net)
    print(f"== {path.parent}: {rates(e)}")
    ends, acts = collections.Counter(), collections.Counter()
    for i in np.flatnonzero(e.timeout):
        last = slice(max(0, e.length[i] - 20), e.length[i])
        acts.update(ACTION_NAMES[a] for a in e.action_TN[last, i])
        gap = e.ego_gap_TN[e.length[i] - 1, i]
        ends["no occupied crossing ahead" if np.isnan(gap) else "before the stop point" if gap > 0 else "past the stop point"] += 1
    print(f"  time-outs end: {dict(ends)}; actions of their last 20 decisions: {dict(acts.most_common())}")
    alive = ~np.isnan(e.cv_TN)
    standing = alive & (e.ego_speed_TN < STANDING)
    timed_out = np.broadcast_to(e.timeout[None, :], e.cv_TN.shape)
    for name, sel in (("standing, time-outs", standing & timed_out), ("standing, other episodes", standing & ~timed_out),
                      ("moving", alive & ~standing)):
        if sel.any():
            print(f"  {name:25s} decisions {int(sel.sum()):5d}, c_v mean {np.nanmean(e.cv_TN[sel]):.3f}, "
                  f"mean Q {np.nanmean(e.q_mean_TN[sel]):.3f}")
    print(f"  5% random actions:        {rates(ts.run(net, action_hook=random_actions(0.05)))}")
    print(f"  take way after 10 standing: {rates(ts.run(net, action_hook=take_way_after(10, cfg.env.obs_speed_scale)))}",
          flush=True)
