"""TorchRL's own DQN pieces on the intersection env with the env's own action spec (issue 34, item 1):
``QValueActor``, ``DQNLoss`` (action space left to the spec), ``EGreedyModule`` and ``check_env_specs``.

TorchRL's convention for a policy's spec is the per-sample one: ``env.action_spec`` of a batch-``[]`` env,
``env.action_spec_unbatched`` of a batched one (``QValueActor`` checks the action's shape against it)."""

import pytest
import torch
from torchrl.data import ReplayBuffer, LazyTensorStorage
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate
from tensordict.nn import TensorDictSequential

from rpf_torchrl.envs import FALLBACK_ACTION, IntersectionEnv

N = 7  # the env's actions: 6 learned + the fallback a_safe


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def _qnet():
    torch.manual_seed(0)
    return MLP(in_features=27, out_features=N, num_cells=[8])


def test_qvalue_actor_takes_the_env_spec_as_in_the_issue():
    actor = QValueActor(_qnet(), in_keys=["observation"], spec=IntersectionEnv().action_spec)
    assert actor.action_space == "categorical"


@pytest.mark.parametrize("batch", [[], [4]])
def test_qvalue_actor_with_the_env_spec_and_mask_drives_the_env(batch):
    env = IntersectionEnv(batch_size=batch, seed=0)
    spec = env.action_spec_unbatched if batch else env.action_spec
    actor = QValueActor(_qnet(), in_keys=["observation"], spec=spec, action_mask_key="action_mask")
    td = env.rollout(20, actor, break_when_any_done=False)  # the env raises on an illegal action
    assert td["action"].dtype == torch.int64 and td["action"].shape == (*batch, 20)
    assert bool(td["action_mask"].gather(-1, td["action"].unsqueeze(-1)).all())


def test_dqn_loss_leaves_the_action_space_to_the_env_spec():
    env = IntersectionEnv(batch_size=[4], seed=0)
    actor = QValueActor(_qnet(), in_keys=["observation"], spec=env.action_spec_unbatched,
                        action_mask_key="action_mask")
    loss = DQNLoss(actor, delay_value=True, double_dqn=True)
    assert loss.action_space == "categorical"
    loss.make_value_estimator(gamma=0.99)
    data = env.rollout(10, actor, break_when_any_done=False).reshape(-1)
    out = loss(data)
    assert out["loss"].requires_grad and torch.isfinite(out["loss"])
    out["loss"].backward()
    SoftUpdate(loss, eps=0.99).step()


def test_dqn_loss_takes_the_env_spec_as_action_space():
    env = IntersectionEnv(seed=0)
    loss = DQNLoss(QValueActor(_qnet(), in_keys=["observation"], spec=env.action_spec), action_space=env.action_spec)
    assert loss.action_space == "categorical"


def test_stock_dqn_pipeline_egreedy_and_replay():
    """The stock TorchRL DQN of a tutorial, on the env as it is: QValueActor + EGreedyModule (both with
    the env's spec and its mask), a rollout, a replay buffer and DQNLoss."""
    torch.manual_seed(0)
    env = TransformedEnv(IntersectionEnv(batch_size=[8], seed=1), StepCounter())
    check_env_specs(env, seed=0)
    value = QValueActor(_qnet(), in_keys=["observation"], spec=env.action_spec_unbatched,
                        action_mask_key="action_mask")
    explore = EGreedyModule(spec=env.action_spec_unbatched, action_mask_key="action_mask", eps_init=1.0, eps_end=0.1,
                            annealing_num_steps=100)
    policy = TensorDictSequential(value, explore)
    with set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(30, policy, break_when_any_done=False)
    assert bool(data["action_mask"].gather(-1, data["action"].unsqueeze(-1)).all())
    assert set(data["action"].unique().tolist()) >= {0, 1, FALLBACK_ACTION}  # ε = 1: random legal actions
    rb = ReplayBuffer(storage=LazyTensorStorage(1000), batch_size=16)
    rb.extend(data.reshape(-1))
    loss = DQNLoss(value, delay_value=True)
    loss.make_value_estimator(gamma=0.99)
    loss(rb.sample())["loss"].backward()


def test_check_env_specs_of_the_bare_env():
    torch.manual_seed(0)
    check_env_specs(IntersectionEnv(seed=0), seed=0)
    check_env_specs(IntersectionEnv(batch_size=[3], seed=0), seed=0)


@pytest.mark.parametrize("batch", [[], [16]])
def test_egreedy_module_with_the_env_spec_as_it_is(batch):
    """``EGreedyModule(spec=env.action_spec)`` (the batched spec of a batched env too): random actions
    are legal (it writes the mask into the spec it holds; the env's equality and rand_action ignore it)."""
    torch.manual_seed(0)
    env = IntersectionEnv(batch_size=batch, seed=2, n_vehicles_min=1, n_vehicles_max=1)
    value = QValueActor(_qnet(), in_keys=["observation"], spec=env.action_spec_unbatched, action_mask_key="action_mask")
    explore = EGreedyModule(spec=env.action_spec, action_mask_key="action_mask", eps_init=1.0, eps_end=1.0)
    with set_exploration_type(ExplorationType.RANDOM):
        data = env.rollout(40, TensorDictSequential(value, explore), break_when_any_done=False)
    assert bool(data["action_mask"].gather(-1, data["action"].unsqueeze(-1)).all())
    assert set(data["action"].unique().tolist()) == {0, 1, 2, FALLBACK_ACTION}  # one vehicle: follow car 2..4 masked
    check_env_specs(env, seed=0)
