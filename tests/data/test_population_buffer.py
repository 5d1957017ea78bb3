"""PopulationReplayBuffer: seed i's memory is bit for bit BootstrapReplayBuffer(seed=s_i), saved and
restored in the single buffer's format."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from rpf_torchrl.data import BootstrapReplayBuffer, PopulationReplayBuffer

KEYS = ["observation", "action", ("next", "observation"), ("next", "reward"), ("next", "terminated")]


def step(S: int, n: int, t: int, gen: torch.Generator) -> TensorDict:
    """``[S, n]`` transitions: unique ids in observation[..., 0]; some time-outs and terminations."""
    ids = torch.arange(S * n, dtype=torch.float32).view(S, n) + 1000 * t
    obs = torch.randn(S, n, 27, generator=gen)
    obs[..., 0] = ids
    truncated = torch.rand(S, n, 1, generator=gen) < 0.2
    terminated = torch.rand(S, n, 1, generator=gen) < 0.1
    return TensorDict(
        {
            "observation": obs,
            "action": torch.randint(6, (S, n), generator=gen),
            "prior_value": torch.randn(S, n, 3, 6, generator=gen),
            ("next", "observation"): obs + 0.5,
            ("next", "reward"): torch.randn(S, n, 1, generator=gen),
            ("next", "terminated"): terminated,
            ("next", "truncated"): truncated,
            ("next", "done"): terminated | truncated,
        },
        batch_size=[S, n],
    )


def assert_same(x: TensorDict, y: TensorDict):
    assert x.batch_size == y.batch_size
    assert sorted(map(str, x.keys(True, True))) == sorted(map(str, y.keys(True, True)))
    for key in x.keys(True, True):
        assert x[key].dtype == y[key].dtype and torch.equal(x[key], y[key]), key


def make(seeds, K, p_add, keys):
    kw = dict(capacity=40, num_members=K, p_add=p_add, batch_size=8, sample_keys=keys)
    return PopulationReplayBuffer(seeds=seeds, **kw), [BootstrapReplayBuffer(seed=s, **kw) for s in seeds]


@pytest.mark.parametrize("K, p_add", [(3, 0.5), (20, 0.5), (1, 1.0)])  # int16 / int32 masks; DQN
@pytest.mark.parametrize("keys", [KEYS, KEYS + ["prior_value", "bootstrap_mask"], None])
def test_each_seed_is_its_single_buffer(K, p_add, keys):
    seeds, n = [3, 7, 11], 3
    pop, singles = make(seeds, K, p_add, keys)
    gen = torch.Generator().manual_seed(0)
    for t in range(30):  # wraps every seed's 40 slots; seeds drop different numbers of time-outs
        data = step(len(seeds), n, t, gen)
        pop.extend(data)
        for rb, part in zip(singles, data.unbind(0)):
            rb.extend(part)
        assert pop.lengths == [len(rb) for rb in singles]
        if t >= 2:
            assert_same(pop.sample(), torch.cat([rb.sample() for rb in singles]))
    assert len(set(pop.cursors)) > 1  # the seeds' memories did diverge


@pytest.mark.parametrize("direction", ["population to single", "single to population"])
def test_a_seed_saved_by_one_resumes_in_the_other(tmp_path, direction):
    seeds = [5, 6]
    pop, singles = make(seeds, 4, 0.5, KEYS + ["prior_value"])
    gen = torch.Generator().manual_seed(1)
    for t in range(20):
        data = step(2, 3, t, gen)
        pop.extend(data)
        for rb, part in zip(singles, data.unbind(0)):
            rb.extend(part)
        pop.sample(), [rb.sample() for rb in singles]
    if direction == "population to single":
        pop.dumps(1, tmp_path / "seed")
        restored = BootstrapReplayBuffer(seed=seeds[1], capacity=40, num_members=4, batch_size=8,
                                         sample_keys=KEYS + ["prior_value"])
        restored.loads(tmp_path / "seed")
        for t in range(20, 30):
            data = step(2, 3, t, gen)[1]
            restored.extend(data), singles[1].extend(data)
            assert_same(restored.sample(), singles[1].sample())
    else:
        fresh, _ = make(seeds, 4, 0.5, KEYS + ["prior_value"])
        for i, rb in enumerate(singles):
            rb.dumps(tmp_path / f"seed{i}")
            fresh.loads(i, tmp_path / f"seed{i}")
        assert fresh.lengths == pop.lengths and fresh.cursors == pop.cursors
        for t in range(20, 30):
            data = step(2, 3, t, gen)
            fresh.extend(data), pop.extend(data)
            assert_same(fresh.sample(), pop.sample())


def test_bad_batches_are_refused():
    pop, _ = make([0, 1], 3, 0.5, KEYS)
    with pytest.raises(ValueError, match=r"batch \[2, n\]"):
        pop.extend(step(3, 2, 0, torch.Generator().manual_seed(0)))
    with pytest.raises(ValueError, match="at least one seed"):
        PopulationReplayBuffer(seeds=[])
    with pytest.raises(ValueError, match="p_add"):
        PopulationReplayBuffer(seeds=[0], p_add=0.0)
