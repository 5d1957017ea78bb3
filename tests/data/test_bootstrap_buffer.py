"""BootstrapReplayBuffer / BootstrapSampler: masks, member-aligned sampling, timeouts, persistence."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from tensordict.utils import unravel_key
from torchrl.data import LazyTensorStorage

from rpf_torchrl.data import BITS_KEY, BootstrapReplayBuffer, BootstrapSampler


def transitions(n: int, *, start: int = 0, truncated=None, terminated=None) -> TensorDict:
    """``n`` transitions whose ``observation[:, 0]`` is a unique id ``start..start+n-1``."""
    ids = torch.arange(start, start + n, dtype=torch.float32)
    obs = torch.zeros(n, 27)
    obs[:, 0] = ids
    false = torch.zeros(n, 1, dtype=torch.bool)
    truncated = false.clone() if truncated is None else truncated
    terminated = false.clone() if terminated is None else terminated
    return TensorDict(
        {
            "observation": obs,
            "action_mask": torch.ones(n, 6, dtype=torch.bool),
            "action": torch.arange(n) % 6,
            "collision": false.clone(),
            "goal_reached": false.clone(),
            "ensemble_index": torch.arange(n) % 3,
            ("collector", "traj_ids"): torch.arange(start, start + n) // 7,
            ("next", "observation"): obs + 0.5,
            ("next", "action_mask"): torch.ones(n, 6, dtype=torch.bool),
            ("next", "reward"): ids.unsqueeze(-1) / 10,
            ("next", "done"): truncated | terminated,
            ("next", "terminated"): terminated,
            ("next", "truncated"): truncated,
        },
        batch_size=[n],
    )


def stored_ids(rb) -> torch.Tensor:
    return rb.storage.leaf("observation")[: len(rb), 0].long()


def stored_mask(rb) -> torch.Tensor:
    return rb.get_bootstrap_mask()


@pytest.mark.parametrize("K", [5, 20, 70])  # int16 / int32 bit-packed masks, and bool masks for K > 63
def test_sample_is_member_aligned_and_only_from_own_subset(K):
    rb = BootstrapReplayBuffer(capacity=1000, num_members=K, p_add=0.5, batch_size=16, seed=0)
    rb.extend(transitions(300))
    mask = stored_mask(rb)
    assert mask.shape == (300, K) and mask.dtype == torch.bool
    assert rb.storage.leaf(rb.sampler.storage_key).dtype == {5: torch.int16, 20: torch.int32, 70: torch.bool}[K]
    for _ in range(20):
        batch = rb.sample()
        assert batch.batch_size == torch.Size([K, 16])
        assert batch["index"].shape == (K, 16) and batch["index"].dtype == torch.int64
        assert batch["bootstrap_mask"].shape == (K, 16, K)
        assert "bootstrap_bits" not in batch.keys()
        for k in range(K):
            assert mask[batch["index"][k], k].all()  # row k only from m_k
            assert batch["bootstrap_mask"][k, :, k].all()
        # the returned data are the stored transitions at those indices
        assert torch.equal(batch["observation"], rb.storage.leaf("observation")[batch["index"]])


def test_other_keys_pass_through_untouched_and_input_not_modified():
    rb = BootstrapReplayBuffer(capacity=100, num_members=2, batch_size=8, seed=1)
    data = transitions(40)
    keys_before = set(data.keys(True, True))
    rb.extend(data)
    assert set(data.keys(True, True)) == keys_before  # no "bootstrap_mask"/"index" added to the caller's td
    batch = rb.sample()
    ids = batch["observation"][..., 0].long()
    for key in ["ensemble_index", ("collector", "traj_ids"), "collision", ("next", "reward"), "action"]:
        assert torch.equal(batch[key], data[key][ids]), key


def test_sample_keys_restricts_the_returned_keys():
    keys = ["observation", "action", ("next", "observation"), ("next", "reward")]
    rb = BootstrapReplayBuffer(capacity=100, num_members=2, batch_size=4, seed=1, sample_keys=keys)
    rb.extend(transitions(40))
    batch = rb.sample()
    assert set(batch.keys(True, True)) == {"observation", "action", ("next", "observation"), ("next", "reward"), "index"}
    assert batch["observation"].shape == (2, 4, 27)
    assert torch.equal(batch["observation"], rb.storage.leaf("observation")[batch["index"]])


def _chi2_critical(df: int, alpha: float) -> float:
    """Upper-alpha chi-square quantile, Wilson–Hilferty (relative error < 1e-3 for df >= 30)."""
    z = torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(1.0 - alpha)).item()
    h = 2.0 / (9.0 * df)
    return df * (1.0 - h + z * math.sqrt(h)) ** 3


def test_uniform_within_each_member_subset_chi_square():
    K, n, M = 3, 200, 64
    rb = BootstrapReplayBuffer(capacity=n, num_members=K, p_add=0.5, batch_size=M, seed=2)
    rb.extend(transitions(n))
    mask = stored_mask(rb)
    counts = torch.zeros(K, n)
    for _ in range(400):  # 25_600 draws per member, ~256 per cell
        idx = rb.sample()["index"]
        for k in range(K):
            counts[k] += torch.bincount(idx[k], minlength=n).float()
    for k in range(K):
        subset = mask[:, k]
        assert counts[k][~subset].sum() == 0
        observed = counts[k][subset]
        expected = observed.sum() / subset.sum()
        chi2 = ((observed - expected) ** 2 / expected).sum().item()
        df = int(subset.sum()) - 1
        # alpha = 1e-3 on each of the K members; the test is seeded, so it is deterministic.
        assert chi2 < _chi2_critical(df, 1e-3), (k, chi2, df)
        # and not suspiciously regular either (lower tail)
        assert chi2 > df - 5 * math.sqrt(2 * df)


@pytest.mark.parametrize("p_add", [0.5, 0.2])
def test_mask_rate_is_p_add(p_add):
    K, n = 10, 20_000
    rb = BootstrapReplayBuffer(capacity=n, num_members=K, p_add=p_add, seed=3)
    rb.extend(transitions(n))
    mask = stored_mask(rb).float()
    sd_all = math.sqrt(p_add * (1 - p_add) / (n * K))
    assert abs(mask.mean().item() - p_add) < 5 * sd_all
    sd_member = math.sqrt(p_add * (1 - p_add) / n)
    assert ((mask.mean(0) - p_add).abs() < 5 * sd_member).all()
    # members are drawn independently: the correlation between two members' masks is ~0
    corr = torch.corrcoef(mask.T)[0, 1].item()
    assert abs(corr) < 5 / math.sqrt(n)


@pytest.mark.parametrize("K", [1, 10])
def test_p_add_one_gives_all_true(K):
    rb = BootstrapReplayBuffer(capacity=500, num_members=K, p_add=1.0, batch_size=32, seed=4)
    rb.extend(transitions(500))
    assert stored_mask(rb).all()
    batch = rb.sample()
    assert batch.batch_size == torch.Size([K, 32])
    assert rb.sampler.last_num_candidates == K * 32  # p_add = 1: no rejection at all


def test_truncated_last_transitions_dropped_terminated_kept():
    n = 10
    truncated = torch.zeros(n, 1, dtype=torch.bool)
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    truncated[3] = True  # timeout: dropped
    terminated[6] = True  # terminal: kept
    truncated[8] = terminated[8] = True  # both: a real terminal, kept
    rb = BootstrapReplayBuffer(capacity=100, num_members=2, seed=5)
    index = rb.extend(transitions(n, truncated=truncated, terminated=terminated))
    assert index.shape == (n - 1,)
    assert sorted(stored_ids(rb).tolist()) == [i for i in range(n) if i != 3]
    assert len(rb) == n - 1

    keep_all = BootstrapReplayBuffer(capacity=100, num_members=2, seed=5, drop_truncated=False)
    keep_all.extend(transitions(n, truncated=truncated, terminated=terminated))
    assert len(keep_all) == n


def test_extend_flattens_a_collector_batch_and_drops_per_env_timeouts():
    B, T = 3, 4
    truncated = torch.zeros(B * T, 1, dtype=torch.bool)
    truncated[[3, 7]] = True  # last step of env 0 and env 1 timed out
    data = transitions(B * T, truncated=truncated).reshape(B, T)
    rb = BootstrapReplayBuffer(capacity=100, num_members=2, seed=6)
    rb.extend(data)
    assert sorted(stored_ids(rb).tolist()) == [i for i in range(B * T) if i not in (3, 7)]
    assert rb.add(transitions(1, start=100)[0]) >= 0
    assert rb.add(transitions(1, start=101, truncated=torch.ones(1, 1, dtype=torch.bool))[0]) == -1
    assert len(rb) == B * T - 2 + 1


def test_extend_only_timeouts_stores_nothing():
    rb = BootstrapReplayBuffer(capacity=10, num_members=2, seed=6)
    index = rb.extend(transitions(2, truncated=torch.ones(2, 1, dtype=torch.bool)))
    assert index.numel() == 0 and len(rb) == 0


def test_seeded_reproducible_and_global_rng_untouched():
    def run(seed):
        rb = BootstrapReplayBuffer(capacity=1000, num_members=4, batch_size=8, seed=seed)
        rb.extend(transitions(200))
        rb.extend(transitions(50, start=200))
        return stored_mask(rb).clone(), torch.stack([rb.sample()["index"] for _ in range(5)])

    state = torch.get_rng_state()
    m1, s1 = run(7)
    assert torch.equal(torch.get_rng_state(), state)  # neither masks nor sampling use the global RNG
    m2, s2 = run(7)
    m3, s3 = run(8)
    assert torch.equal(m1, m2) and torch.equal(s1, s2)
    assert not torch.equal(m1, m3) and not torch.equal(s1, s3)


@pytest.mark.parametrize("mode", ["dumps", "state_dict"])
def test_save_restore_continues_identically(tmp_path, mode):
    def make(seed):
        return BootstrapReplayBuffer(capacity=300, num_members=3, batch_size=8, seed=seed)

    rb = make(9)
    rb.extend(transitions(200))
    for _ in range(3):
        rb.sample()
    restored = make(1234)  # a different seed: everything must come from the saved state
    if mode == "dumps":
        rb.dumps(tmp_path / "rb")
        restored.loads(tmp_path / "rb")
    else:
        restored.load_state_dict(rb.state_dict())
    assert len(restored) == len(rb)
    assert torch.equal(stored_mask(restored), stored_mask(rb))
    for step in range(4):
        a, b = rb.sample(), restored.sample()
        assert torch.equal(a["index"], b["index"])
        assert (a == b).all()
        # new data: same masks drawn, same write positions (the circular writer wraps at 300)
        ia = rb.extend(transitions(60, start=1000 + 60 * step))
        ib = restored.extend(transitions(60, start=1000 + 60 * step))
        assert torch.equal(ia, ib)
        assert torch.equal(stored_mask(restored), stored_mask(rb))
        assert torch.equal(stored_ids(restored), stored_ids(rb))


def test_circular_overwrite_keeps_masks_aligned_with_transitions():
    cap, K = 50, 4
    rb = BootstrapReplayBuffer(capacity=cap, num_members=K, p_add=0.5, batch_size=16, seed=10)
    mask_of_id = {}
    start = 0
    for n in [30, 30, 17, 40]:  # wraps around twice
        index = rb.extend(transitions(n, start=start))
        masks = rb.get_bootstrap_mask(index)
        for i, m in zip(range(start, start + n), masks):
            mask_of_id[i] = m.clone()
        start += n
    assert len(rb) == cap
    ids = stored_ids(rb)
    assert sorted(ids.tolist()) == list(range(start - cap, start))  # the newest `cap` transitions
    for slot, i in enumerate(ids.tolist()):
        assert torch.equal(stored_mask(rb)[slot], mask_of_id[i])
    for _ in range(20):
        batch = rb.sample()
        batch_ids = batch["observation"][..., 0].long()
        for k in range(K):
            for i in batch_ids[k].tolist():
                assert mask_of_id[i][k]  # row k only from transitions whose *own* mask has k


def test_error_when_a_member_has_no_transitions():
    rb = BootstrapReplayBuffer(capacity=100, num_members=3, p_add=0.5, batch_size=4, seed=11)
    rb.extend(transitions(50))
    mask = rb.get_bootstrap_mask()
    mask[:, 1] = False
    rb.set_bootstrap_mask(torch.arange(len(rb)), mask)
    with pytest.raises(RuntimeError, match="member 1 has no transitions"):
        rb.sample()
    empty = BootstrapReplayBuffer(capacity=10, num_members=2, seed=0)
    with pytest.raises(RuntimeError, match="empty"):
        empty.sample()


def test_rare_member_is_completed_exactly():
    rb = BootstrapReplayBuffer(capacity=1000, num_members=2, p_add=0.5, batch_size=8, seed=12)
    rb.extend(transitions(1000))
    mask = rb.get_bootstrap_mask()
    mask[:, 0] = False
    mask[[17, 523], 0] = True  # member 0 has only two transitions
    rb.set_bootstrap_mask(torch.arange(len(rb)), mask)
    batch = rb.sample()
    assert set(batch["index"][0].tolist()) <= {17, 523}
    assert mask[batch["index"][1], 1].all()


def test_sampling_cost_does_not_depend_on_buffer_size():
    # The sampler draws a fixed number of candidates, set by (M, p_add) only; it never scans the
    # storage in the normal path (the exact O(N) fallback is only for a member with ~no data).
    K, M = 10, 32
    expected = K * BootstrapSampler(num_members=K, p_add=0.5).candidates_per_member(M)
    for n in [200, 100_000]:
        rb = BootstrapReplayBuffer(capacity=n, num_members=K, p_add=0.5, batch_size=M, seed=13)
        rb.extend(transitions(n))
        drawn = []
        for _ in range(200):
            rb.sample()
            drawn.append(rb.sampler.last_num_candidates)
            assert not rb.sampler.last_used_fallback
        assert max(drawn) <= 2 * expected  # at worst a second round for a few rows
        assert sum(d == expected for d in drawn) >= 190  # almost always one round


def test_candidates_per_member_formula():
    s = BootstrapSampler(num_members=1, p_add=0.5)
    assert s.candidates_per_member(32) == math.ceil((32 + 4 * math.sqrt(16)) / 0.5) == 96
    assert BootstrapSampler(num_members=1, p_add=1.0).candidates_per_member(32) == 32


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_members=0), "num_members must be an int >= 1, got 0"),
        (dict(num_members=True), "num_members"),
        (dict(p_add=0.0), r"p_add must be a float in \(0, 1\], got 0.0"),
        (dict(p_add=1.5), "got 1.5"),
        (dict(batch_size=0), "batch_size must be an int >= 1, got 0"),
        (dict(capacity=0), "capacity must be an int >= 1, got 0"),
        (dict(capacity=2.5), "got 2.5"),
    ],
)
def test_range_checks(kwargs, match):
    with pytest.raises(ValueError, match=match):
        BootstrapReplayBuffer(**kwargs)


def test_rejects_own_components():
    with pytest.raises(TypeError, match="sampler"):
        BootstrapReplayBuffer(capacity=10, sampler=BootstrapSampler())


def test_sampler_state_mismatch_is_an_error():
    a = BootstrapSampler(num_members=3, p_add=0.5)
    b = BootstrapSampler(num_members=4, p_add=0.5)
    with pytest.raises(ValueError, match="num_members=3"):
        b.load_state_dict(a.state_dict())


def test_mask_encoding_round_trip_and_set_get():
    for K in [1, 10, 15, 16, 31, 32, 63, 64]:
        sampler = BootstrapSampler(num_members=K, p_add=0.5, mask_seed=K)
        mask = sampler.draw_masks(100)
        mask[0] = True  # all bits set: the largest packed value
        assert torch.equal(sampler.decode(sampler.encode(mask)), mask), K
    rb = BootstrapReplayBuffer(capacity=20, num_members=10, seed=15)
    rb.extend(transitions(20))
    new = torch.zeros(3, 10, dtype=torch.bool)
    new[:, 4] = True
    rb.set_bootstrap_mask(torch.tensor([2, 5, 7]), new)
    assert torch.equal(rb.get_bootstrap_mask(torch.tensor([2, 5, 7])), new)
    with pytest.raises(ValueError, match="bool mask"):
        rb.set_bootstrap_mask(torch.tensor([0]), torch.ones(1, 9, dtype=torch.bool))


def test_a_sampled_batch_can_be_stored_again_with_fresh_masks():
    rb = BootstrapReplayBuffer(capacity=100, num_members=3, batch_size=4, seed=16)
    rb.extend(transitions(20))
    batch = rb.sample()[0]  # member 0's row, with its bootstrap_mask [4, 3] and index
    index = rb.extend(batch)
    assert index.shape == (4,) and len(rb) == 24
    assert rb.storage.leaf("bootstrap_mask") is None and rb.storage.leaf(BITS_KEY) is not None  # K <= 63: only the packed entry


@pytest.mark.parametrize("K", [10, 20, 40, 70])  # int16 / int32 / int64 bit-packed masks, bool masks
def test_each_row_is_the_first_hits_of_its_candidate_stream(K):
    # The sampled row k is exactly the first M candidates (in draw order) that are in member k's
    # subset, from the K x C uniform candidates of the sampler's generator: rejection sampling, so
    # i.i.d. uniform on the subset. Checked against a plain per-row reference on the same candidates.
    M = 16
    rb = BootstrapReplayBuffer(capacity=2000, num_members=K, p_add=0.5, batch_size=M, seed=15)
    rb.extend(transitions(1500))
    sampler, mask = rb.sampler, stored_mask(rb)
    C = sampler.candidates_per_member(M)
    checked = 0
    for _ in range(30):
        state = sampler._rng.get_state()
        index = rb.sample()["index"]
        if sampler.last_num_rounds > 1:
            continue
        cand = torch.randint(len(rb), (K, C), generator=torch.Generator().set_state(state))
        for k in range(K):
            hits = cand[k][mask[cand[k], k]]
            assert torch.equal(index[k], hits[:M])
        checked += 1
    assert checked >= 25


# ------------------------------------------------------------------ the storage's gather-only read
LOSS_LIKE_KEYS = [
    "observation", "action",
    ("next", "observation"), ("next", "action_mask"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
]


def assert_same_batch(x, y):
    assert x.batch_size == y.batch_size
    assert sorted(map(str, x.keys(True, True))) == sorted(map(str, y.keys(True, True)))
    for key in x.keys(True, True):
        a, b = x[key], y[key]
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert torch.equal(a.reshape(-1).view(torch.uint8), b.reshape(-1).view(torch.uint8)), key


def torchrl_read(rb, index):
    """What TorchRL's own LazyTensorStorage read gives for ``index``, selected and decoded like the buffer's."""
    data = LazyTensorStorage.get(rb.storage, index)
    keys = rb.storage._read_keys()
    data = data.select(*keys) if rb.sample_keys is not None else data.exclude("index")
    if rb.sampler.packed and BITS_KEY in data.keys():
        data.set("bootstrap_mask", rb.sampler.decode(data.pop(BITS_KEY)))
    return data


@pytest.mark.parametrize("K", [5, 20, 70])  # int16 / int32 bit-packed masks, bool masks
@pytest.mark.parametrize("keys", [None, LOSS_LIKE_KEYS, LOSS_LIKE_KEYS + ["bootstrap_mask"]])
def test_gather_read_equals_torchrl_read(K, keys):
    rb = BootstrapReplayBuffer(capacity=120, num_members=K, batch_size=16, seed=3, sample_keys=keys)
    for step in range(4):  # wraps the circular storage (capacity 120)
        rb.extend(transitions(50, start=50 * step))
        batch = rb.sample()
        index = batch["index"]
        assert_same_batch(batch.exclude("index"), torchrl_read(rb, index))
        for other in (torch.tensor([3, 0, 7]), torch.tensor(5)):  # other index shapes
            assert_same_batch(rb.storage.get(other), torchrl_read(rb, other))
    assert_same_batch(rb.storage.get(slice(2, 9)), torchrl_read(rb, slice(2, 9)))
    # the mask written through set_bootstrap_mask is what the next read returns
    idx = torch.arange(0, 120, 3)
    new = torch.zeros(idx.numel(), K, dtype=torch.bool)
    new[:, 0] = True
    rb.set_bootstrap_mask(idx, new)
    assert torch.equal(rb.get_bootstrap_mask(idx), new)
    if keys is not None and "bootstrap_mask" in keys:
        assert torch.equal(rb.storage.get(idx)["bootstrap_mask"], new)


def test_gather_read_is_bit_exact_for_any_dtype_and_value():
    n = 64
    td = transitions(n)
    td["action"] = torch.arange(n, dtype=torch.int64) + 2**53 + 1  # not representable in float32
    td["observation"][:, 1] = float("nan")
    td["observation"][:, 2] = -0.0
    td["observation"][:, 3] = 1e-45  # a denormal
    td["wide"] = torch.randn(n, 2, 3, dtype=torch.float64)
    td["small"] = torch.randint(-100, 100, (n, 3), dtype=torch.int8)
    keys = ["observation", "action", "wide", "small", ("next", "done")]
    rb = BootstrapReplayBuffer(capacity=100, num_members=3, batch_size=8, seed=2, sample_keys=keys)
    rb.extend(td)
    for _ in range(3):
        batch = rb.sample()
        assert_same_batch(batch.exclude("index"), torchrl_read(rb, batch["index"]))


def test_sample_keys_set_later_are_followed():
    rb = BootstrapReplayBuffer(capacity=300, num_members=4, batch_size=8, seed=5)
    rb.extend(transitions(250))
    assert "observation" in rb.sample().keys() and "bootstrap_mask" in rb.sample().keys()
    for keys in (LOSS_LIKE_KEYS, ["observation", "ensemble_index"], LOSS_LIKE_KEYS[:2]):
        rb.sample_keys = list(keys)
        batch = rb.sample()
        assert set(batch.keys(True, True)) == {unravel_key(k) for k in keys} | {"index"}
        assert_same_batch(batch.exclude("index"), torchrl_read(rb, batch["index"]))


@pytest.mark.parametrize("mode", ["dumps", "state_dict"])
def test_save_restore_continues_identically(tmp_path, mode):
    def make(seed):
        return BootstrapReplayBuffer(capacity=300, num_members=3, batch_size=8, seed=seed, sample_keys=LOSS_LIKE_KEYS)

    rb = make(9)
    rb.extend(transitions(200))
    for _ in range(3):
        rb.sample()
    restored = make(1234)
    restored.extend(transitions(250, start=5000))  # other data
    restored.sample()
    if mode == "dumps":
        rb.dumps(tmp_path / "rb")
        restored.loads(tmp_path / "rb")
    else:
        restored.load_state_dict(rb.state_dict())
    for step in range(4):
        assert_same_batch(rb.sample(), restored.sample())
        ia = rb.extend(transitions(60, start=1000 + 60 * step))
        ib = restored.extend(transitions(60, start=1000 + 60 * step))
        assert torch.equal(ia, ib)


def test_direct_storage_writes_are_read():
    a = BootstrapReplayBuffer(capacity=50, num_members=2, batch_size=64, seed=1, sample_keys=["observation"])
    a.extend(transitions(50))
    a.sample()
    a.storage.leaf("observation")[:] = 7.0
    assert bool((a.sample()["observation"] == 7.0).all())


@pytest.mark.parametrize("kwarg", ["storage", "prefetch", "writer", "generator"])
def test_own_components_and_prefetch_are_refused(kwarg):
    with pytest.raises(TypeError, match=kwarg):
        BootstrapReplayBuffer(capacity=10, **{kwarg: 2})


def test_pickle_round_trip_samples_identically():
    import pickle

    a = BootstrapReplayBuffer(capacity=100, num_members=3, batch_size=8, seed=6, sample_keys=LOSS_LIKE_KEYS)
    a.extend(transitions(90))
    a.sample()
    b = pickle.loads(pickle.dumps(a))
    assert_same_batch(a.sample(), b.sample())


class _RunsCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        from pathlib import Path

        return (Path.touch, (Path(self.marker),))


def _dumped(tmp_path):
    rb = BootstrapReplayBuffer(capacity=300, num_members=3, batch_size=8, seed=9)
    rb.extend(transitions(200))
    rb.dumps(tmp_path / "rb")
    return tmp_path / "rb"


def test_dumps_writes_no_pickle_and_loads_refuses_one_without_unpickling(tmp_path):
    import pickle

    path = _dumped(tmp_path)
    assert not [p for p in path.rglob("*") if p.suffix in (".pkl", ".pickle")]
    marker = tmp_path / "ran"
    with open(path / "prefetch.pkl", "wb") as f:
        pickle.dump(_RunsCode(marker), f)
    fresh = BootstrapReplayBuffer(capacity=300, num_members=3, batch_size=8, seed=1)
    with pytest.raises(ValueError, match="prefetch.pkl"):
        fresh.loads(path)
    assert not marker.exists()


@pytest.mark.parametrize("change", ["truncate", "pad", "delete"])
def test_loads_names_a_replay_memmap_of_the_wrong_size(tmp_path, change):
    path = _dumped(tmp_path)
    obs = path / "storage" / "observation.memmap"
    data = obs.read_bytes()
    if change == "truncate":
        obs.write_bytes(data[: len(data) // 2])
    elif change == "pad":
        obs.write_bytes(data + b"\0" * 8)
    else:
        obs.unlink()
    fresh = BootstrapReplayBuffer(capacity=300, num_members=3, batch_size=8, seed=1)
    with pytest.raises(ValueError, match=r"observation\.memmap has .* needs 32400 bytes"):
        fresh.loads(path)


# ------------------------------------------------------------------ issue 34, item 6: disk-backed replay
@pytest.mark.parametrize("K", [3, 70])  # bit-packed masks, and the [K] bool masks of K > 63
@pytest.mark.parametrize("keys", [None, ["observation", ("next", "reward"), "bootstrap_mask"]])
def test_memmap_backed_buffer_samples_bit_for_bit_like_the_in_memory_one(tmp_path, K, keys):
    from torchrl.data import LazyMemmapStorage

    from rpf_torchrl.data import BootstrapMemmapStorage

    def make(**kw):
        return BootstrapReplayBuffer(num_members=K, batch_size=8, seed=3, sample_keys=keys, **kw)

    mem = make(capacity=120)
    disk = make(storage=LazyMemmapStorage(120, scratch_dir=tmp_path / "mm"))
    assert isinstance(disk.storage, BootstrapMemmapStorage) and disk.capacity == 120
    for step in range(5):  # 5 x 50 transitions: the circular writer wraps twice
        trunc = torch.zeros(50, 1, dtype=torch.bool)
        trunc[7 * step % 50] = True  # a timeout, dropped by both
        assert torch.equal(mem.extend(transitions(50, start=50 * step, truncated=trunc)),
                           disk.extend(transitions(50, start=50 * step, truncated=trunc)))
        for _ in range(3):
            a, b = mem.sample(), disk.sample()
            assert set(a.keys(True, True)) == set(b.keys(True, True))
            for key in a.keys(True, True):
                assert a[key].dtype == b[key].dtype and torch.equal(a[key], b[key]), key
                assert type(b[key]) is torch.Tensor  # in memory, not a view of the file
    assert torch.equal(mem.get_bootstrap_mask(), disk.get_bootstrap_mask())
    assert any((tmp_path / "mm").rglob("*.memmap"))  # the data is on disk
    # and a memmap buffer's dumps is restored by an in-memory one (the same folder format)
    disk.dumps(tmp_path / "saved")
    back = make(capacity=120)
    back.loads(tmp_path / "saved")
    for _ in range(3):
        a, b = disk.sample(), back.sample()
        assert all(torch.equal(a[k], b[k]) for k in a.keys(True, True))


def test_a_passed_storage_is_adopted_or_refused_with_the_fix():
    from torchrl.data import LazyMemmapStorage, ListStorage

    from rpf_torchrl.data import BootstrapStorage

    rb = BootstrapReplayBuffer(num_members=2, batch_size=4, seed=0, storage=LazyTensorStorage(64))
    assert isinstance(rb.storage, BootstrapStorage) and rb.capacity == 64
    rb.extend(transitions(20))
    assert rb.sample()["observation"].shape == (2, 4, 27)
    assert BootstrapReplayBuffer(seed=0).capacity == 500_000  # the paper's default without a storage
    with pytest.raises(ValueError, match="capacity=100 but the storage's max_size is 64"):
        BootstrapReplayBuffer(capacity=100, storage=LazyMemmapStorage(64))
    with pytest.raises(TypeError, match="storage must be a torchrl LazyTensorStorage or LazyMemmapStorage"):
        BootstrapReplayBuffer(storage=ListStorage(10))
    full = LazyTensorStorage(10)
    full.set(torch.arange(3), TensorDict(a=torch.zeros(3), batch_size=[3]))
    with pytest.raises(ValueError, match="storage= must be empty"):
        BootstrapReplayBuffer(storage=full)
    with pytest.raises(ValueError, match="ndim=1"):
        BootstrapReplayBuffer(storage=LazyTensorStorage(10, ndim=2))


# ------------------------------------------------------------------ issue 34, item 7: misuse, one line naming the fix
def test_misuse_of_the_buffer_gives_one_line_errors_naming_the_key_or_argument():
    rb = BootstrapReplayBuffer(capacity=50, num_members=3, batch_size=4, seed=0)
    rb.extend(transitions(10))
    changed_obs = transitions(5)
    changed_obs["observation"] = torch.zeros(5, 26)
    changed_dtype = transitions(5)
    changed_dtype["observation"] = torch.zeros(5, 27, dtype=torch.float64)
    picky = BootstrapReplayBuffer(capacity=50, num_members=3, batch_size=4, seed=0, sample_keys=["obs"])
    picky.extend(transitions(10))
    cases = [
        # used to store all 5 and return the first index
        (lambda: rb.add(transitions(5)), ValueError, r"add stores one transition .*got \[5\]: use extend"),
        # used to fail in torch naming no key
        (lambda: rb.extend(changed_obs), ValueError, r"'observation' is torch.float32 \[26\] per transition, the stored ones torch.float32 \[27\]"),
        (lambda: rb.extend(changed_dtype), ValueError, r"'observation' is torch.float64 \[27\] per transition"),
        # used to be silent: a missing key left the slot's old value, a new key was dropped
        (lambda: rb.extend(transitions(5).exclude("action")), KeyError, r"missing \['action'\], new \[\]"),
        (lambda: rb.extend(transitions(5).set("extra", torch.zeros(5))), KeyError, r"missing \[\], new \['extra'\]"),
        # used to be a torch max() error, a math domain error, and int(2.5) silently
        (lambda: rb.sample(0), ValueError, "batch_size .* must be an int >= 1, got 0"),
        (lambda: rb.sample(-1), ValueError, "must be an int >= 1, got -1"),
        (lambda: rb.sample(2.5), ValueError, "must be an int >= 1, got 2.5"),
        # used to return only 'index'
        (lambda: picky.sample(), KeyError, r"sample_keys \[.*obs.*\] are not stored"),
        (lambda: BootstrapReplayBuffer(seed="1"), TypeError, "seed must be None or an int"),
        (lambda: BootstrapReplayBuffer(capacity=50, num_members=3).sample(), RuntimeError, "empty .*extend it"),
    ]
    for call, err, match in cases:
        with pytest.raises(err, match=match) as info:
            call()
        assert "\n" not in str(info.value), str(info.value)
    assert len(rb) == 10  # nothing was stored by the refused calls
    assert rb.add(transitions(1)[0]) == 10
