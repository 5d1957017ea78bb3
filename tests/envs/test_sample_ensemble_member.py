"""SampleEnsembleMember: uniform per-episode ν, partial resets, carried through steps, seeding, specs."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rpf_torchrl.envs import SampleEnsembleMember

K = 10


@pytest.fixture
def make_env(mock_env_cls):
    def _make(batch=(), seed=0, k=K, **kw):
        return TransformedEnv(mock_env_cls(batch, **kw), SampleEnsembleMember(num_members=k, seed=seed))

    return _make


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_check_env_specs(batch, make_env):
    env = make_env(batch)
    check_env_specs(env)
    spec = env.observation_spec["ensemble_index"]
    assert spec.shape == batch and spec.dtype == torch.int64 and spec.space.n == K
    assert "ensemble_index" in env.state_spec.keys()


def test_uniform_over_members(make_env):
    env = make_env((20000,), horizons=torch.full((20000,), 5))
    idx = env.reset()["ensemble_index"]
    assert idx.dtype == torch.int64 and idx.shape == (20000,)
    assert idx.min() >= 0 and idx.max() < K
    counts = torch.bincount(idx, minlength=K).double()
    expected = idx.numel() / K
    chi2 = ((counts - expected) ** 2 / expected).sum().item()
    assert chi2 < 33.7, (chi2, counts)  # chi-square, 9 dof, p ~ 1e-4


def test_partial_reset_keeps_other_rows(make_env):
    B = 2000
    env = make_env((B,))
    td = env.reset()
    first = td["ensemble_index"].clone()
    reset = torch.zeros(B, 1, dtype=torch.bool)
    reset[::2] = True
    td.set("_reset", reset)
    second = env.reset(td)["ensemble_index"]
    keep = ~reset.squeeze(-1)
    assert torch.equal(second[keep], first[keep])
    changed = (second[~keep] != first[~keep]).float().mean().item()
    assert 0.85 < changed < 0.95  # new draw: differs with probability 1 - 1/K


def test_partial_reset_in_transform_itself(make_env):
    # EnvBase.reset also masks non-reset rows afterwards; the transform must be right on its own
    # (TransformedEnv._reset only passes on state-spec keys, so this also checks the state spec).
    B = 400
    env = make_env((B,))
    td = env.reset()
    first = td["ensemble_index"].clone()
    reset = torch.zeros(B, 1, dtype=torch.bool)
    reset[:100] = True
    td.set("_reset", reset)
    out = env._reset(td)["ensemble_index"]
    assert torch.equal(out[100:], first[100:])
    assert (out[:100] != first[:100]).float().mean() > 0.8


def test_carried_through_steps_and_resampled_at_auto_reset(make_env):
    env = make_env((6,), horizons=torch.tensor([2, 3, 4, 5, 7, 50]))
    td = env.rollout(40, break_when_any_done=False)  # [6, 40]
    idx, nxt = td["ensemble_index"], td["next", "ensemble_index"]
    done = td["next", "done"].squeeze(-1)
    assert torch.equal(idx, nxt)  # same ν in root and next of every transition
    # constant within an episode: ν changes between t and t+1 only after a done at t
    same = idx[:, 1:] == idx[:, :-1]
    assert same[~done[:, :-1]].all()
    assert (~same[done[:, :-1]]).float().mean() > 0.7  # and is redrawn after most dones
    assert (idx[5] == idx[5, 0]).all()  # the row that never finishes keeps its ν


def test_full_reset_redraws_all(make_env):
    env = make_env((1000,))
    a = env.reset()["ensemble_index"]
    b = env.reset()["ensemble_index"]
    assert (a != b).float().mean() > 0.85


def test_seeded_reproducible_and_state_round_trip(make_env):
    e1, e2, e3 = make_env((50,), seed=3), make_env((50,), seed=3), make_env((50,), seed=4)
    assert torch.equal(e1.reset()["ensemble_index"], e2.reset()["ensemble_index"])
    assert not torch.equal(e2.reset()["ensemble_index"], e3.reset()["ensemble_index"])
    # e1 is one reset behind e2 now; checkpoint e2 and restore into e3
    state = e2.transform.state_dict()
    e3.transform.load_state_dict(state)
    nxt2, nxt3 = e2.reset()["ensemble_index"], e3.reset()["ensemble_index"]
    assert torch.equal(nxt2, nxt3)
    # set_seed restarts the sequence
    e1.transform.set_seed(3)
    e4 = make_env((50,), seed=3)
    assert torch.equal(e1.reset()["ensemble_index"], e4.reset()["ensemble_index"])


def test_step_without_index_raises(make_env):
    env = make_env((2,))
    td = env.reset().exclude("ensemble_index")
    td["action"] = torch.zeros(2, dtype=torch.int64)
    with pytest.raises(KeyError, match="ensemble_index"):
        env.step(td)


def test_custom_key_and_validation(mock_env_cls):
    env = TransformedEnv(mock_env_cls((3,)), SampleEnsembleMember(num_members=2, seed=0, ensemble_index_key="nu"))
    check_env_specs(env)
    assert env.reset()["nu"].max() <= 1
    with pytest.raises(ValueError, match="num_members.*0"):
        SampleEnsembleMember(num_members=0)
    with pytest.raises(NotImplementedError):
        SampleEnsembleMember(num_members=2)(TensorDict({}, []))


def test_single_member_always_zero(make_env):
    env = make_env((5,), k=1)
    assert (env.rollout(10, break_when_any_done=False)["ensemble_index"] == 0).all()


@pytest.mark.parametrize("seed", [3, [3, 4]])
def test_a_reset_of_no_row_keeps_every_index_and_draws_nothing(seed, make_env):
    env = make_env((4,), seed=seed)
    td = env.reset()
    t = env.transform
    state = [g.clone() for g in t.get_extra_state()["generator_state"]]
    td.set("_reset", torch.zeros(4, 1, dtype=torch.bool))
    out = env.reset(td)
    assert torch.equal(out["ensemble_index"], td["ensemble_index"])
    assert all(torch.equal(a, b) for a, b in zip(t.get_extra_state()["generator_state"], state))


def test_issue34_the_transform_checks_the_policys_output_before_the_env_steps(mock_env_cls):
    """K of the actor's action_value against num_members, and the action's encoding against the env's spec."""
    from torchrl.envs import TransformedEnv

    env = TransformedEnv(mock_env_cls(batch_size=(4,)), SampleEnsembleMember(num_members=3, seed=0))
    td = env.reset()
    td["action"] = torch.zeros(4, dtype=torch.int64)
    td["action_value"] = torch.zeros(4, 5, 6)
    with pytest.raises(ValueError, match=r"num_members=3\) draws members 0\.\.2, but the actor's 'action_value' has 5 "
                                         r"members .*set num_members=5"):
        env.step(td.clone())
    td["action_value"] = torch.zeros(4, 3, 6)
    env.step(td.clone())  # matching K
    td["action_value"] = torch.zeros(4, 6)  # not an ensemble's [*B, K, A] (e.g. TorchRL's QValueActor): not checked
    env.step(td.clone())
    td = td.exclude("action_value")
    td["action"] = torch.zeros(4, 1, dtype=torch.int64)  # an index of the spec's size: the env's to read
    env.step(td.clone())
    td["action"] = torch.zeros(4, 7, dtype=torch.int64)  # a one-hot action for an integer spec
    with pytest.raises(ValueError, match=r"'action' of shape \[4, 7\] .*Categorical\(n=7\) of shape \[4\]: build the "
                                         r"actor with action_spec=env\.action_spec"):
        env.step(td.clone())
    # no action_value_key: K is not checked
    env = TransformedEnv(mock_env_cls(batch_size=(4,)), SampleEnsembleMember(num_members=3, action_value_key=None))
    td = env.reset()
    td["action"], td["action_value"] = torch.zeros(4, dtype=torch.int64), torch.zeros(4, 5, 6)
    env.step(td)
