"""Property-based tests of the environment's public API (reset / step / rand_action / set_seed) over random
sequences: observations stay finite and in [-1, 1], illegal input is refused with ValueError, and a refused
call corrupts nothing (a twin env that never saw it stays identical)."""

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from rpf_torchrl.envs import IntersectionEnv

FALLBACK = 6

OPS = st.lists(
    st.one_of(
        st.tuples(st.just("step"), st.integers(0, 2**31 - 1)),          # legal random actions (rand_action)
        st.tuples(st.just("fallback"), st.integers(0, 2**31 - 1)),      # some rows take the fallback a_safe
        st.tuples(st.just("reset"), st.integers(0, 2**31 - 1)),         # full or partial reset
        st.tuples(st.just("seed"), st.integers(0, 2**31 - 1)),          # set_seed
        st.tuples(st.just("illegal"), st.sampled_from(["masked", "negative", "too_large", "float", "shape"])),
    ),
    min_size=1,
    max_size=12,
)


def _check_outputs(td: TensorDict, batch: int) -> None:
    obs = td["observation"]
    assert obs.shape == (batch, 27) and obs.dtype == torch.float32
    assert bool(torch.isfinite(obs).all())
    assert bool((obs.abs() <= 1).all()), obs.abs().max()
    assert td["action_mask"].shape == (batch, 7) and td["action_mask"].dtype == torch.bool
    assert bool(td["action_mask"][:, 6].all())  # the fallback a_safe is always legal


def _illegal_action(kind: str, td: TensorDict, batch: int):
    mask = td["action_mask"]
    action = mask.float().argmax(-1)  # a legal one per row, then spoilt
    if kind == "masked":
        rows, cols = (~mask).nonzero(as_tuple=True)
        if rows.numel() == 0:
            return None  # every action legal in every row: nothing to mask
        action[rows[0]] = cols[0]
    elif kind == "negative":
        action[0] = -1
    elif kind == "too_large":
        action[-1] = FALLBACK + 1
    elif kind == "float":
        action = action.float()
    else:
        action = torch.zeros(batch, 2, dtype=torch.int64)  # one action too many per row
    return action


def _state(env) -> dict:
    return _copy(dict(env.state_dict()))


def _copy(x):
    if isinstance(x, torch.Tensor):
        return x.clone()
    if isinstance(x, dict):
        return {k: _copy(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_copy(v) for v in x)
    return x


def _same_state(a, b) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_state(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same_state(x, y) for x, y in zip(a, b))
    return a == b


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(batch=st.integers(1, 4), seed=st.integers(0, 2**31 - 1), ops=OPS)
def test_random_api_sequences_keep_observations_valid_and_refusals_harmless(batch, seed, ops):
    env = IntersectionEnv(batch_size=[batch], seed=seed)
    twin = IntersectionEnv(batch_size=[batch], seed=seed)  # sees every accepted call, never a refused one
    td, td_twin = env.reset(), twin.reset()
    _check_outputs(td, batch)
    for op, arg in ops:
        if op == "illegal":
            action = _illegal_action(arg, td, batch)
            if action is None:
                continue
            before = _state(env)
            with pytest.raises(ValueError):
                env.step(td.clone().set("action", action))
            assert _same_state(_state(env), before), f"a refused {arg} action changed the env's state"
            continue
        if op == "seed":
            env.set_seed(arg)
            twin.set_seed(arg)
            continue
        if op == "reset":
            partial = torch.Generator().manual_seed(arg)
            r = torch.rand(batch, 1, generator=partial) < 0.5
            if bool(r.any()) and not bool(r.all()):
                td = env.reset(td.clone().set("_reset", r))  # TorchRL's partial reset: the current td + "_reset"
                td_twin = twin.reset(td_twin.clone().set("_reset", r))
            else:
                td, td_twin = env.reset(), twin.reset()
        else:
            torch.manual_seed(arg)
            td = env.rand_action(td)
            if op == "fallback":
                td["action"] = torch.where(torch.rand(batch) < 0.5, torch.full((batch,), FALLBACK), td["action"])
            td_twin["action"] = td["action"].clone()
            out, out_twin = env.step(td), twin.step(td_twin)
            nxt = out["next"]
            _check_outputs(nxt, batch)
            assert bool(torch.isfinite(nxt["reward"]).all())
            assert bool((nxt["reward"] <= 1).all())  # +1 at the goal minus a jerk penalty >= 0 (unbounded below: fallback)
            assert not bool((nxt["terminated"] & nxt["truncated"]).any())  # a timeout never terminates
            assert torch.equal(nxt["done"], nxt["terminated"] | nxt["truncated"])
            done = nxt["done"]
            td = nxt.exclude("reward", "done", "terminated", "truncated")
            td_twin = out_twin["next"].exclude("reward", "done", "terminated", "truncated")
            if bool(done.any()):  # start new episodes where one ended (TorchRL's partial reset)
                td = env.reset(td.clone().set("_reset", done))
                td_twin = twin.reset(td_twin.clone().set("_reset", done))
        _check_outputs(td, batch)
        assert torch.equal(td["observation"], td_twin["observation"])  # the refusals left no trace
        assert torch.equal(td["action_mask"], td_twin["action_mask"])
    assert _same_state(_state(env), _state(twin))
