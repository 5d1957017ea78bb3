"""Misuse of the loss, the network and update_step: one-line errors that name the key, dtype or shape and the fix."""

import pytest
import torch
from tensordict import TensorDict

from rpf_torchrl.modules import EnsembleQNetwork
from rpf_torchrl.objectives import EnsembleDQNLoss, make_loss_and_updater, update_step

K, M = 3, 4


def _batch(over=None, **kw):
    d = {"observation": torch.rand(K, M, 27), "action": torch.randint(6, (K, M)),
         ("next", "observation"): torch.rand(K, M, 27), ("next", "action_mask"): torch.ones(K, M, 7, dtype=torch.bool),
         ("next", "reward"): torch.zeros(K, M, 1), ("next", "done"): torch.zeros(K, M, 1, dtype=torch.bool),
         ("next", "terminated"): torch.zeros(K, M, 1, dtype=torch.bool)}
    d.update({**(over or {}), **kw})
    return TensorDict(d, batch_size=[K, M])


CASES = [
    ("float action", lambda: _batch(action=torch.rand(K, M)), ValueError, "integer action indices"),
    ("action out of range", lambda: _batch(action=torch.full((K, M), 7)), ValueError, r"must be in \[0, 5\]"),
    ("reward [K, M]", lambda: _batch({("next", "reward"): torch.zeros(K, M)}), ValueError, "'reward'.*shape"),
    ("terminated [K, M]", lambda: _batch({("next", "terminated"): torch.zeros(K, M, dtype=torch.bool)}),
     ValueError, "'terminated'.*shape"),
    ("no reward", lambda: _batch().exclude(("next", "reward")), KeyError, "has no.*reward"),
    ("no action", lambda: _batch().exclude("action"), KeyError, "has no.*action"),
    ("no next observation", lambda: _batch().exclude(("next", "observation")), KeyError, "has no.*observation"),
    ("narrow mask", lambda: _batch({("next", "action_mask"): torch.ones(K, M, 3, dtype=torch.bool)}),
     ValueError, "bool mask"),
    ("float mask", lambda: _batch({("next", "action_mask"): torch.ones(K, M, 7)}), ValueError, "bool mask"),
    ("float64 observation", lambda: _batch(observation=torch.rand(K, M, 27, dtype=torch.float64)),
     TypeError, "store it as torch.float32"),
]


@pytest.mark.parametrize("name,make,error,match", CASES, ids=[c[0] for c in CASES])
def test_a_bad_batch_gives_one_line_naming_the_fault(name, make, error, match):
    loss = EnsembleDQNLoss(EnsembleQNetwork(num_members=K))
    with pytest.raises(error, match=match) as info:
        loss(make())
    assert "\n" not in str(info.value).strip()


def test_the_good_batch_still_trains():
    loss = EnsembleDQNLoss(EnsembleQNetwork(num_members=K))
    assert torch.isfinite(loss(_batch())["loss"])


@pytest.mark.parametrize("dtype", [torch.float64, torch.int64])
def test_the_network_names_a_wrong_observation_dtype(dtype):
    with pytest.raises(TypeError, match=r"pass observation.to\(torch.float32\)"):
        EnsembleQNetwork(num_members=2)(torch.zeros(5, 27, dtype=dtype))


def test_update_step_refuses_what_is_neither_a_buffer_nor_a_batch():
    loss, updater, optim = make_loss_and_updater(EnsembleQNetwork(num_members=K))
    with pytest.raises(TypeError, match="buffer must be a replay buffer"):
        update_step(None, loss, optim, updater)
