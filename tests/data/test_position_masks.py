"""``masks="position"``: the authors' Keras bootstrap memory (a mask per position counted from the oldest
transition, drawn while the memory fills), against the default mask per transition (Algorithm 1)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from rpf_torchrl import config
from rpf_torchrl.data import BootstrapReplayBuffer, PopulationReplayBuffer
from rpf_torchrl.data.bootstrap import BITS_KEY, MASK_MODES

from .test_population_buffer import assert_same, step


def transitions(n: int, start: int) -> TensorDict:
    """``n`` transitions whose observation[:, 0] is a unique id ``start..start+n-1``; no time-outs."""
    obs = torch.zeros(n, 4)
    obs[:, 0] = torch.arange(start, start + n, dtype=torch.float32)
    false = torch.zeros(n, 1, dtype=torch.bool)
    return TensorDict({"observation": obs, ("next", "truncated"): false, ("next", "terminated"): false}, [n])


def fill(rb, writes: int, n: int = 5, start: int = 0) -> int:
    for t in range(writes):
        rb.extend(transitions(n, start))
        start += n
    return start


def test_the_config_names_the_buffers_modes():
    assert config.MASK_MODES == MASK_MODES
    with pytest.raises(ValueError, match="agent.bootstrap_masks"):
        config.to_config(config.compose(["training=debug", "agent.bootstrap_masks=member"]))
    with pytest.raises(ValueError, match="masks must be one of"):
        BootstrapReplayBuffer(capacity=10, masks="slot")


@pytest.mark.parametrize("K", [3, 70])  # packed bits; a bool mask
def test_until_full_it_is_the_default_bit_for_bit_then_the_table_stays_and_no_mask_is_drawn(K):
    kw = dict(capacity=50, num_members=K, batch_size=6, seed=1)
    pos, ref = BootstrapReplayBuffer(masks="position", **kw), BootstrapReplayBuffer(**kw)
    for t in range(10):  # 50 transitions: exactly full
        pos.extend(transitions(5, 5 * t))
        ref.extend(transitions(5, 5 * t))
        if t >= 3:  # every one of 70 members has a transition
            assert_same(pos.sample(), ref.sample())
    key = pos.sampler.storage_key
    table = pos.storage.leaf(key).clone()
    rng = pos.sampler._mask_rng.get_state().clone()
    fill(pos, 7, start=50)  # 35 more: the oldest 35 are overwritten
    assert torch.equal(pos.storage.leaf(key), table)  # the mask table is never redrawn ...
    assert torch.equal(pos.sampler._mask_rng.get_state(), rng)  # ... and no mask is drawn once full
    assert pos.sampler.oldest == 35
    ids = pos.storage.leaf("observation")[:, 0].long()
    assert sorted(ids.tolist()) == list(range(35, 85))
    # the transition in slot i has the mask of its position from the oldest, (i - 35) % 50
    masks = table if K > 63 else pos.sampler.decode(table)
    slots = torch.arange(50)
    assert torch.equal(pos.get_bootstrap_mask(), masks[(slots - 35) % 50])
    batch = pos.sample()
    for k in range(K):  # row k only from transitions whose position is in member k's table
        assert bool(masks[(batch["index"][k] - 35) % 50, k].all())
    assert torch.equal(batch["bootstrap_mask"], masks[(batch["index"] - 35) % 50])
    # and a transition changes subsets as it ages: slot i's mask differs from the one it was stored with
    assert not torch.equal(pos.get_bootstrap_mask(), masks)


def test_over_its_life_every_member_draws_every_transition_unlike_the_default():
    """The authors' memory once full (their code's sampling, reviewed in
    outputs/paper_sweep/keras_check/authors_code.md): no transition is left to half the members."""
    K, cap = 2, 100
    draws = {}
    for mode in MASK_MODES:
        rb = BootstrapReplayBuffer(capacity=cap, num_members=K, batch_size=16, seed=0, masks=mode)
        count = torch.zeros(K, 1200)
        fill(rb, cap, n=1)
        for t in range(cap, 1200):
            rb.extend(transitions(1, t))
            batch = rb.sample()
            ids = batch["observation"][..., 0].long()
            for k in range(K):
                count[k].index_add_(0, ids[k], torch.ones(ids.shape[1]))
        draws[mode] = count[:, 2 * cap : 1200 - cap]  # transitions that lived a whole life in the full memory
    both = lambda c: float(((c[0] > 0) & (c[1] > 0)).float().mean())  # noqa: E731
    assert both(draws["position"]) > 0.95
    assert both(draws["transition"]) < 0.4  # ~p_add**2 = 0.25: each kept by both members' subsets only
    assert float((draws["transition"] == 0).float().mean()) > 0.4  # ~half of each member's never drawn


@pytest.mark.parametrize("keys", [None, ["observation", "bootstrap_mask"]])
def test_each_seed_of_a_population_is_its_single_buffer_past_full(keys):
    seeds, n, K = [3, 7], 3, 3
    kw = dict(capacity=40, num_members=K, p_add=0.5, batch_size=8, sample_keys=keys, masks="position")
    pop, singles = PopulationReplayBuffer(seeds=seeds, **kw), [BootstrapReplayBuffer(seed=s, **kw) for s in seeds]
    gen = torch.Generator().manual_seed(0)
    for t in range(40):  # wraps every seed's 40 slots, at different times (different time-outs dropped)
        data = step(len(seeds), n, t, gen)
        pop.extend(data)
        for rb, part in zip(singles, data.unbind(0)):
            rb.extend(part)
        assert [s.oldest for s in pop.samplers] == [rb.sampler.oldest for rb in singles]
        if t >= 2:
            assert_same(pop.sample(), torch.cat([rb.sample() for rb in singles]))
    assert all(s.oldest for s in pop.samplers) and len({s.oldest for s in pop.samplers}) > 1
    assert torch.equal(pop.single(0).get_bootstrap_mask(), singles[0].get_bootstrap_mask())


def test_a_full_position_memory_saved_and_restored_samples_as_the_original(tmp_path):
    kw = dict(capacity=30, num_members=3, batch_size=4, seed=2, masks="position")
    rb = BootstrapReplayBuffer(**kw)
    fill(rb, 9)  # 45 written: full, oldest at 15
    rb.dumps(tmp_path / "rb")
    back = BootstrapReplayBuffer(**kw)
    back.loads(tmp_path / "rb")
    assert back.sampler.oldest == rb.sampler.oldest == 15
    for t in range(5):
        for b in (rb, back):
            b.extend(transitions(5, 100 + 5 * t))
        assert_same(rb.sample(), back.sample())
    pop = PopulationReplayBuffer(seeds=[2], **{k: v for k, v in kw.items() if k != "seed"})
    pop.loads(0, tmp_path / "rb")
    assert pop.samplers[0].oldest == 15
