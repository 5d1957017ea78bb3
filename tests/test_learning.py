"""End-to-end learning on a tiny MDP: BootstrapReplayBuffer + EnsembleDQNLoss + EnsembleQNetwork.

The MDP: a 3-state chain. State ``s`` has one correct action ``CORRECT[s]`` among its available ones
(``MASK[s]``, some actions masked). The correct action moves to ``s + 1`` (reward 0); in the last state it
reaches the goal (+1, terminated). Any other available action is a "collision" (−1, terminated). The
optimal greedy policy follows ``CORRECT``; ``Q*(s, CORRECT[s]) = γ^(2−s)``.

Training follows Algorithm 1: each episode acts greedily on one member ν drawn uniformly (approximate
Thompson sampling), every transition gets a Bernoulli(p_add) mask per member, each member trains on its
own bootstrap subset. The assertions are the paper's central property: the greedy mean policy solves the
task, the coefficient of variation of the chosen action's Q over members is low on visited states and
clearly higher on states never seen.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from rpf_torchrl.data import BootstrapReplayBuffer
from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import make_loss_and_updater

S = 3
CORRECT = [1, 3, 5]
MASK = torch.tensor(
    [[1, 1, 1, 0, 0, 0], [1, 1, 0, 1, 1, 0], [1, 1, 1, 1, 1, 1]],
    dtype=torch.bool,
)
NO_ACTION = torch.zeros(6, dtype=torch.bool)


def cv_of_greedy_mean_action(q_BKA: torch.Tensor, mask_BA: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy action on the member mean (available actions only) and its c_v = std/|mean| (population std)."""
    mean = q_BKA.mean(-2)
    action = torch.where(mask_BA, mean, -torch.inf).argmax(-1)
    q_chosen = q_BKA.gather(-1, action[:, None, None].expand(-1, q_BKA.shape[-2], 1)).squeeze(-1)
    return action, q_chosen.std(-1, unbiased=False) / q_chosen.mean(-1).abs()


def test_rpf_ensemble_learns_tiny_mdp_and_is_uncertain_off_distribution(one_thread):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    enc = torch.rand(S + 1, 27, generator=g) * 2 - 1  # observation of each state (+ a terminal one)
    K = 5
    net = EnsembleQNetwork(num_members=K, prior_scale=1.0)
    loss_fn, updater, optim = make_loss_and_updater(net, target_update_interval=100, lr=1e-3)
    rb = BootstrapReplayBuffer(capacity=10_000, num_members=K, p_add=0.5, batch_size=32, seed=0)

    def env_step(s: int, a: int) -> tuple[int, float, bool]:
        if a != CORRECT[s]:
            return S, -1.0, True
        return (S, 1.0, True) if s == S - 1 else (s + 1, 0.0, False)

    def episode(policy) -> tuple[TensorDict, float]:
        s, rows = 0, []
        while True:
            a = policy(s)
            s2, r, term = env_step(s, a)
            rows.append(
                TensorDict(
                    {
                        "observation": enc[s],
                        "action_mask": MASK[s],
                        "action": torch.tensor(a),
                        ("next", "observation"): enc[s2],
                        ("next", "action_mask"): MASK[s2] if s2 < S else NO_ACTION,
                        ("next", "reward"): torch.tensor([r]),
                        ("next", "done"): torch.tensor([term]),
                        ("next", "terminated"): torch.tensor([term]),
                        ("next", "truncated"): torch.tensor([False]),
                    },
                    batch_size=[],
                )
            )
            if term:
                return torch.stack(rows), r
            s = s2

    def uniform_policy(s: int) -> int:
        available = MASK[s].nonzero().squeeze(-1)
        return int(available[torch.randint(len(available), (1,), generator=g)])

    def member_policy(nu: int):
        def act(s: int) -> int:
            with torch.no_grad():
                q = net(enc[s])[nu]
            return int(torch.where(MASK[s], q, -torch.inf).argmax())

        return act

    for _ in range(30):  # a short random warm-up so that every member has data
        rb.extend(episode(uniform_policy)[0])
    returns = []
    for _ in range(300):
        nu = int(torch.randint(K, (1,), generator=g))
        data, ret = episode(member_policy(nu))
        returns.append(ret)
        rb.extend(data)
        for _ in range(2 * len(data)):
            out = loss_fn(rb.sample())
            optim.zero_grad(set_to_none=True)
            out["loss"].backward()
            optim.step()
            updater.step()

    assert sum(returns[-50:]) / 50 > 0.9  # Thompson-sampling members mostly solve it late in training
    with torch.no_grad():
        q_visited = net(enc[:S])  # [S, K, 6]
        actions, cv_visited = cv_of_greedy_mean_action(q_visited, MASK)
        assert actions.tolist() == CORRECT  # the greedy mean policy solves the MDP
        mean_q = q_visited.mean(1)[torch.arange(S), actions]
        torch.testing.assert_close(mean_q, torch.tensor([0.99**2, 0.99, 1.0]), atol=0.05, rtol=0)

        far = torch.rand(200, 27, generator=g) * 2 - 1  # states never seen in training
        _, cv_far = cv_of_greedy_mean_action(net(far), torch.ones(200, 6, dtype=torch.bool))

    assert cv_visited.max() < 0.05, cv_visited
    assert cv_far.median() > 0.15, cv_far.median()
    assert cv_far.quantile(0.1) > 2 * cv_visited.max()
