"""The env under TorchRL's and gymnasium's own machinery (issue 10, item 5), and the population seeding API."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import (
    ActionMask,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
    check_env_specs,
)
from torchrl.modules import EGreedyModule

import rpf_torchrl.envs as E
from rpf_torchrl.envs import FALLBACK_ACTION, N_ACTIONS, IntersectionEnv

A = N_ACTIONS + 1


def _assert_legal(rollout):
    mask = rollout["action_mask"].reshape(-1, A)
    act = rollout["action"].reshape(-1, 1)
    assert mask.gather(1, act).all(), "an action outside the tensordict's action_mask was taken"
    assert mask[:, FALLBACK_ACTION].all()
    nxt = rollout["next", "action_mask"].reshape(-1, A)
    assert nxt.any(-1).all() and nxt[:, FALLBACK_ACTION].all()


def _make4():
    return IntersectionEnv(batch_size=[4], seed=0)


# ---------------------------------------------------------------- TorchRL
def test_mask_and_spec_agree():
    env = IntersectionEnv(batch_size=[3], seed=0)
    td = env.reset()
    assert env.action_spec.n == A and env.action_spec.mask is None
    assert env.observation_spec["action_mask"].shape == (3, A)
    assert td["action_mask"].shape == (3, A) and td["action_mask"][:, FALLBACK_ACTION].all()
    assert env.action_spec_unbatched.n == A


@pytest.mark.parametrize("transform", [StepCounter, RewardSum])
@pytest.mark.parametrize("batch_size", [[], [4]])
def test_transformed_env_random_rollout_after_auto_resets(transform, batch_size):
    torch.manual_seed(0)
    env = TransformedEnv(IntersectionEnv(batch_size=batch_size, seed=1), transform())
    r = env.rollout(250, break_when_any_done=False)  # several episodes: auto-resets happen
    assert r["next", "done"].sum() >= 2
    _assert_legal(r)


def test_check_env_specs_of_transformed_env():
    torch.manual_seed(0)
    check_env_specs(TransformedEnv(_make4(), StepCounter()), seed=0)
    check_env_specs(TransformedEnv(IntersectionEnv(seed=0), RewardSum()), seed=0)


def test_collector_with_init_random_frames():
    torch.manual_seed(0)
    env = TransformedEnv(_make4(), StepCounter())
    col = Collector(env, None, frames_per_batch=80, total_frames=640, init_random_frames=640)
    n = 0
    for batch in col:
        _assert_legal(batch)
        n += batch.numel()
    col.shutdown()
    assert n == 640


@pytest.mark.parametrize("batched", [False, True])
def test_torchrl_action_mask_transform(batched):
    torch.manual_seed(0)
    base = SerialEnv(2, _make4) if batched else _make4()
    env = TransformedEnv(base, ActionMask())
    r = env.rollout(200, break_when_any_done=False)
    _assert_legal(r)


def test_egreedy_module_with_env_spec_and_mask():
    torch.manual_seed(0)
    env = IntersectionEnv(batch_size=[64], seed=0, n_vehicles_min=1, n_vehicles_max=1)
    eg = EGreedyModule(spec=env.action_spec_unbatched, action_mask_key="action_mask", eps_init=1.0, eps_end=1.0)
    td = env.reset()
    td["action"] = torch.zeros(64, dtype=torch.int64)
    seen = set()
    for _ in range(5):
        td = eg(td)
        assert td["action_mask"].gather(1, td["action"].unsqueeze(1)).all()
        seen |= set(td["action"].tolist())
        _, td = env.step_and_maybe_reset(td)
    assert seen == {0, 1, 2, FALLBACK_ACTION}  # one vehicle: follow car 2..4 masked


def test_serial_env_inner_batch_partial_resets_keep_masks():
    """Inner batch [4] inside a batched env: rows not reset keep their mask (no all-False rows)."""
    torch.manual_seed(0)
    env = SerialEnv(2, _make4)

    def policy(td):
        m = td["action_mask"]
        assert m.any(-1).all() and m[..., FALLBACK_ACTION].all()
        td["action"] = torch.multinomial(m.reshape(-1, A).float(), 1).reshape(m.shape[:-1])
        return td

    r = env.rollout(150, policy, break_when_any_done=False)
    done = r["next", "done"].squeeze(-1)
    assert (done.any(1) & ~done.all(1)).any(), "no partial reset inside a worker happened"
    _assert_legal(r)
    # the observation of a row that was not reset carries on (never zeroed by the merge)
    assert (r["observation"].abs().sum(-1) > 0).all()
    env.close()


def test_parallel_env_random_rollout_with_action_mask():
    torch.manual_seed(0)
    env = TransformedEnv(ParallelEnv(2, _make4, mp_start_method="fork"), ActionMask())
    try:
        r = env.rollout(120, break_when_any_done=False)
        _assert_legal(r)
    finally:
        env.close()


def test_torchrl_gym_env_wrapper():
    from torchrl.envs import GymEnv

    torch.manual_seed(0)
    env = TransformedEnv(GymEnv(E.GYM_ID, categorical_action_encoding=True), ActionMask())
    r = env.rollout(150, break_when_any_done=False)
    assert r["next", "done"].any()
    m = r["action_mask"].bool()
    assert m.gather(-1, r["action"].unsqueeze(-1)).all()


# ---------------------------------------------------------------- clear errors
def test_step_before_reset_raises():
    env = IntersectionEnv(batch_size=[2], seed=0)
    td = TensorDict(action=torch.zeros(2, dtype=torch.int64), batch_size=[2])
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(td)


def test_missing_action_raises():
    env = IntersectionEnv(batch_size=[2], seed=0)
    td = env.reset()
    with pytest.raises(KeyError, match="no 'action' entry"):
        env.step(td)


def test_float_reset_mask_raises():
    env = IntersectionEnv(batch_size=[2], seed=0)
    env.reset()
    with pytest.raises(ValueError, match="_reset must be a bool"):
        env.reset(TensorDict(_reset=torch.ones(2, 1), batch_size=[2]))


@pytest.mark.parametrize("bad", [4, 4.0, "4"])
def test_non_sequence_batch_size_raises(bad):
    with pytest.raises(TypeError, match="batch_size"):
        IntersectionEnv(batch_size=bad)


# ---------------------------------------------------------------- gymnasium
def _fresh_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_gym_make_after_import_rpf_torchrl_only():
    p = _fresh_python(
        "import gymnasium, rpf_torchrl, sys\n"
        "assert 'rpf_torchrl.envs' not in sys.modules\n"
        "env = gymnasium.make('rpf_torchrl/Intersection-v0'); obs, _ = env.reset(seed=0)\n"
        "print(obs['action_mask'].shape)"
    )
    assert p.returncode == 0, p.stderr[-2000:]
    assert "(7,)" in p.stdout


def test_gym_make_module_colon_id_form():
    p = _fresh_python(
        "import gymnasium\n"
        "env = gymnasium.make('rpf_torchrl:rpf_torchrl/Intersection-v0'); env.reset(seed=0); print('ok')"
    )
    assert p.returncode == 0, p.stderr[-2000:]


def test_gym_make_vec_sync_samples_with_masks():
    envs = gym.make_vec(E.GYM_ID, num_envs=3, vectorization_mode="sync")
    obs, info = envs.reset(seed=0)
    envs.action_space.seed(0)
    ends = 0
    for _ in range(150):
        mask = obs["action_mask"].astype(np.int8)
        a = envs.action_space.sample(mask=tuple(mask))
        assert mask[np.arange(3), a].all()
        obs, r, term, trunc, info = envs.step(a)
        ends += int((term | trunc).sum())
    assert ends >= 3
    envs.close()


def test_gym_action_masks_and_fallback_option():
    env = gym.make(E.GYM_ID, n_vehicles_min=1, n_vehicles_max=1).unwrapped
    obs, _ = env.reset(seed=0)
    assert env.action_masks().dtype == bool
    assert list(env.action_masks()) == [True, True, True, False, False, False, True]
    assert np.array_equal(env.action_masks(), obs["action_mask"].astype(bool))
    with pytest.raises(ValueError, match="masked"):
        env.step(5)
    # opt-in: a masked action becomes the fallback a_safe (6), the same transition as step(6)
    lenient = gym.make(E.GYM_ID, n_vehicles_min=1, n_vehicles_max=1, illegal_action="fallback").unwrapped
    ref = gym.make(E.GYM_ID, n_vehicles_min=1, n_vehicles_max=1).unwrapped
    lenient.reset(seed=4)
    ref.reset(seed=4)
    o1, r1, *_, i1 = lenient.step(5)
    o2, r2, *_, i2 = ref.step(FALLBACK_ACTION)
    assert i1["illegal_action"] and not i2["illegal_action"]
    assert np.array_equal(o1["observation"], o2["observation"]) and r1 == r2
    with pytest.raises(ValueError, match="out of range"):
        lenient.step(7)  # out of range is never mapped
    with pytest.raises(ValueError):
        gym.make(E.GYM_ID, illegal_action="ignore")


@pytest.mark.parametrize("bad", [1.9, "2", np.float32(2.0), True, np.array([1, 2])])
def test_gym_step_refuses_non_integer_actions(bad):
    env = gym.make(E.GYM_ID).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="integer"):
        env.step(bad)
    env.step(np.int64(1))  # numpy and 0-d integer arrays are integers
    env.step(np.array(0))


def test_gym_unknown_kwarg_is_a_type_error():
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'"):
        E.IntersectionGymEnv(frameskip=1)


def test_sb3_contrib_maskable_ppo_reads_action_masks():
    sb3c = pytest.importorskip("sb3_contrib")
    from sb3_contrib.common.maskable.utils import get_action_masks

    env = gym.make(E.GYM_ID, n_vehicles_min=1, n_vehicles_max=1)
    env.reset(seed=0)
    assert get_action_masks(env).tolist() == env.unwrapped.action_masks().tolist()
    model = sb3c.MaskablePPO("MultiInputPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0)
    model.learn(128)  # would raise on a masked action (the env's default illegal_action="raise")


def test_sb3_dqn_runs_with_the_fallback_option():
    sb3 = pytest.importorskip("stable_baselines3")
    env = gym.make(E.GYM_ID, illegal_action="fallback")
    model = sb3.DQN("MultiInputPolicy", env, learning_starts=50, buffer_size=500, seed=0, verbose=0)
    model.learn(200)


# ---------------------------------------------------------------- population seeding
def _population_and_singles(seeds, n, steps, gen):
    S = len(seeds)
    pop = IntersectionEnv(batch_size=[S * n], seed=list(seeds))
    singles = [IntersectionEnv(batch_size=[n], seed=s) for s in seeds]
    assert pop.seed_groups == S
    td = pop.reset()
    tds = [e.reset() for e in singles]
    for g in range(S):
        assert torch.equal(td["observation"][g * n:(g + 1) * n], tds[g]["observation"])
    phases_differed = False
    for t in range(steps):
        phases_differed |= len(set(pop._phases)) > 1
        a = torch.multinomial(td["action_mask"].float(), 1).squeeze(1)
        if t % 7 == 3:  # force partial resets of arbitrary rows too (incl. a whole group now and then)
            force = torch.rand(S * n, generator=gen) < 0.3
            if t % 21 == 3:
                force[:n] = True
        else:
            force = torch.zeros(S * n, dtype=torch.bool)
        td["action"] = a
        out = pop.step(td)
        nxt = out["next"]
        reset = nxt["done"].squeeze(1) | force
        outs = []
        for g, e in enumerate(singles):
            sl = slice(g * n, (g + 1) * n)
            tg = tds[g]
            tg["action"] = a[sl]
            og = e.step(tg)["next"]
            for key in ("observation", "reward", "done", "terminated", "truncated", "action_mask"):
                assert torch.equal(og[key], nxt[key][sl]), (t, g, key)
            outs.append((og, reset[sl]))
        td = pop.reset(nxt.clone().set("_reset", reset.unsqueeze(1)))
        for g, (og, rg) in enumerate(outs):
            # a single env is reset only when one of its rows is (as TorchRL's step_and_maybe_reset does)
            tds[g] = singles[g].reset(og.clone().set("_reset", rg.unsqueeze(1))) if bool(rg.any()) else og.clone()
            sl = slice(g * n, (g + 1) * n)
            assert torch.equal(tds[g]["observation"], td["observation"][sl]), (t, g)
    return phases_differed


def test_population_groups_match_single_envs_bit_for_bit(gen):
    torch.manual_seed(0)
    _population_and_singles([3, 11, 5], 2, 120, gen)


def test_population_n1_groups_have_their_own_schedule_phase(gen):
    """One row per seed: episodes end at different decisions, each group keeps its own 6/7 step schedule."""
    torch.manual_seed(1)
    assert _population_and_singles([0, 1, 2, 3], 1, 150, gen)  # the groups' phases did differ


def test_population_state_dict_holds_every_group(gen):
    torch.manual_seed(0)
    pop = IntersectionEnv(batch_size=[4], seed=[7, 8])
    td = pop.reset()
    for _ in range(5):
        td["action"] = torch.zeros(4, dtype=torch.int64)
        _, td = pop.step_and_maybe_reset(td)
    sd = pop.state_dict()
    assert len(sd["_extra_state"]["rng_states"]) == 2
    other = IntersectionEnv(batch_size=[4], seed=[0, 0])
    other.reset()
    other.load_state_dict(sd)
    for g0, g1 in zip(pop._generators, other._generators):
        assert torch.equal(g0.get_state(), g1.get_state())
    r0 = pop.reset(TensorDict(_reset=torch.ones(4, 1, dtype=torch.bool), batch_size=[4]))
    r1 = other.reset(TensorDict(_reset=torch.ones(4, 1, dtype=torch.bool), batch_size=[4]))
    assert torch.equal(r0["observation"], r1["observation"])
    with pytest.raises(ValueError, match="seed group"):
        IntersectionEnv(batch_size=[4], seed=[0]).load_state_dict(sd)


def test_int_seed_keeps_todays_numbers():
    """A plain int seed (and a one-element list) draws the episodes of the code before the population API."""
    runs = []
    for seed in (5, [5]):
        env = IntersectionEnv(batch_size=[6], seed=seed)
        td = env.reset()
        assert float(td["observation"].double().sum()) == -6.032666943967342  # measured at 10885c2
        outs = []
        for t in range(30):
            td["action"] = torch.full((6,), t % 2, dtype=torch.int64)
            out, td = env.step_and_maybe_reset(td)
            outs.append(torch.cat([out["next", "observation"], out["next", "reward"], td["observation"]], -1))
        runs.append(torch.stack(outs))
    assert torch.equal(runs[0], runs[1])


@pytest.mark.parametrize(
    "kwargs, err",
    [
        (dict(batch_size=[5], seed=[1, 2]), ValueError),
        (dict(batch_size=[2, 2], seed=[1, 2]), ValueError),
        (dict(batch_size=[4], seed=[1, 2.5]), TypeError),
        (dict(batch_size=[4], seed="3"), TypeError),
    ],
)
def test_bad_population_seeds_raise(kwargs, err):
    with pytest.raises(err, match="seed"):
        IntersectionEnv(**kwargs)


def test_rand_action_is_defined_once_and_refuses_a_mask_of_the_wrong_shape():
    """Issue 32: ``IntersectionEnv.rand_action`` had two definitions (the second silently replaced the first)."""
    import ast
    import inspect

    from rpf_torchrl.envs import intersection

    tree = ast.parse(inspect.getsource(intersection))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "IntersectionEnv")
    names = [n.name for n in cls.body if isinstance(n, ast.FunctionDef)]
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)
    env = IntersectionEnv(batch_size=[3], seed=0)
    td = env.reset()
    torch.manual_seed(0)
    a = env.rand_action(td.clone())["action"]
    torch.manual_seed(0)  # the same draws as one multinomial over the td's mask
    assert torch.equal(a, torch.multinomial(td["action_mask"].float(), 1).reshape(3))
    with pytest.raises(ValueError, match=r"rand_action: 'action_mask' has shape \[3, 6\], expected \[3, 7\]"):
        env.rand_action(td.set("action_mask", td["action_mask"][:, :6]))
