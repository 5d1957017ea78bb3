"""RPF (K=10 ensemble with randomized priors, Thompson exploration) on TorchRL's GymEnv("CartPole-v1"),
with the library's network, member sampler, bootstrap replay, loss and actors; nothing of the intersection.

    python examples/cartpole_rpf.py --seed 0 --steps 50000 [--out curve.csv]

Prints (and writes with --out) the greedy return on 5 test episodes every --eval-every steps, then the
confidence criterion's c_v (of the greedy action, over 5 episodes) on CartPole and on shifted ones (pole
length, cart mass): an ensemble that knows what it does not know is less certain where it has not been.
Curves and the settings tried: outputs/cartpole/README.md.
"""

import argparse
import csv
import math

import gymnasium as gym
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper, RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rpf_torchrl.data import BootstrapReplayBuffer
from rpf_torchrl.envs import SampleEnsembleMember
from rpf_torchrl.modules import EnsembleQNetwork, make_gated_actor, make_thompson_actor
from rpf_torchrl.objectives import make_loss_and_updater, update_step


#: shifted CartPoles for the confidence criterion (pole length / cart mass factors)
SHIFTS = {"CartPole": {}, "pole x2": dict(length=2.0), "pole x0.5": dict(length=0.5), "cart mass x5": dict(masscart=5.0)}


def cartpole(length: float = 1.0, masscart: float = 1.0) -> GymWrapper:
    env = gym.make("CartPole-v1")
    u = env.unwrapped  # gymnasium's CartPole has no options for these
    u.length, u.masscart = u.length * length, u.masscart * masscart
    u.polemass_length, u.total_mass = u.masspole * u.length, u.masspole + u.masscart
    return GymWrapper(env, categorical_action_encoding=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--members", type=int, default=10)
    p.add_argument("--learning-starts", type=int, default=1_000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--huber-delta", type=float, default=10.0)
    p.add_argument("--target-interval", type=int, default=250)
    p.add_argument("--prior-scale", type=float, default=3.0)
    p.add_argument("--eval-every", type=int, default=2_500)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    torch.manual_seed(a.seed)
    torch.set_num_threads(1)
    env = TransformedEnv(cartpole(), RewardSum())
    env.append_transform(SampleEnsembleMember(num_members=a.members, seed=a.seed + 1))
    env.set_seed(a.seed)
    obs_dim, n_actions = env.observation_spec["observation"].shape[-1], env.action_spec.space.n
    net = EnsembleQNetwork(num_members=a.members, prior_scale=a.prior_scale, n_actions=n_actions, obs_dim=obs_dim,
                           num_cells=[64, 64], dueling=False, init="torch")  # the init its benchmark used
    actor = make_thompson_actor(net, action_mask_key=None, action_spec=env.action_spec)
    greedy = make_gated_actor(net, cv_safe=math.inf, fallback_action=0, action_mask_key=None,
                              action_spec=env.action_spec)
    buffer = BootstrapReplayBuffer(capacity=50_000, num_members=a.members, p_add=0.5, batch_size=32,
                                   seed=a.seed + 2)
    loss, target, optim = make_loss_and_updater(net, lr=a.lr, delta=a.huber_delta,
                                                target_update_interval=a.target_interval, use_action_mask=False)
    collector = Collector(env, actor, frames_per_batch=1, total_frames=a.steps,
                          exploration_type=ExplorationType.RANDOM, track_traj_ids=False,
                          auto_register_policy_transforms=False)
    test_env = cartpole()
    rows = []
    for step, data in enumerate(collector, start=1):
        buffer.extend(data)  # Algorithm 1: one environment step, then one update of every member
        if step > a.learning_starts:
            update_step(buffer, loss, optim, target)
        if step % a.eval_every == 0:
            returns = []
            with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
                for episode in range(5):
                    test_env.set_seed(10_000 + episode)
                    returns.append(test_env.rollout(500, greedy)["next", "reward"].sum().item())
            rows.append({"step": step, "greedy_return": sum(returns) / len(returns)})
            print(rows[-1], flush=True)
    collector.shutdown()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for name, shift in SHIFTS.items():  # c_v of the greedy action, 5 episodes
            e = cartpole(**shift)
            e.set_seed(20_000)
            cv = torch.cat([e.rollout(500, greedy)["action_cv"] for _ in range(5)])
            print(f"c_v on {name}: mean {cv.mean():.3f}, p90 {cv.quantile(0.9):.3f}, {cv.numel() / 5:.0f} steps/episode")
    if a.out:
        with open(a.out, "w", newline="") as f:
            writer = csv.DictWriter(f, ["step", "greedy_return"])
            writer.writeheader()
            writer.writerows(rows)
    return rows


if __name__ == "__main__":
    main()
