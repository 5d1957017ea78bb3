"""Config validation, observation bounds (hypothesis), rendering and the gymnasium wrapper."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

import rpf_torchrl.envs as E
from rpf_torchrl.envs import IntersectionConfig, IntersectionEnv, save_gif


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"stop_probability": 1.5}, "env.stop_probability=1.5 is outside [0, 1]"),
        ({"top_probability": -0.1}, "env.top_probability"),
        ({"ego_start_distance_min": 70.0}, "env.ego_start_distance_min=70.0 > env.ego_start_distance_max"),
        ({"other_speed_min": 13.0}, "env.other_speed_min"),
        ({"other_speed_min": -1.0, "other_speed_max": 5.0}, "env.other_speed_min=-1.0 must be a finite number >= 0"),
        ({"ego_desired_speed": 0.0}, "env.ego_desired_speed"),
        ({"ood_speed": 0.0}, "env.ood_speed=0.0"),
        ({"ood_speed": -3.0}, "env.ood_speed"),
        ({"scenarios": ["single", "roundabout"]}, "unknown scenario 'roundabout'"),
        ({"scenario_weights": [0.0, 0.0]}, "env.scenario_weights"),
        ({"scenario_weights": [1.0]}, "env.scenario_weights"),
        ({"n_vehicles_max": 5}, "env.n_vehicles_max=5 is outside [0, 4]"),
        ({"n_vehicles_min": 3, "n_vehicles_max": 2}, "env.n_vehicles_min=3 > env.n_vehicles_max=2"),
        ({"substep_schedule": []}, "env.substep_schedule"),
        ({"sim_dt": -0.04}, "env.sim_dt"),
        ({"max_time": 20.01}, "env.max_time"),
        ({"min_spawn_gap": 20.0}, "env.min_spawn_gap"),
        ({"backend": "numba"}, "env.backend"),
    ],
)
def test_config_validation_names_the_field(overrides, field):
    with pytest.raises(ValueError) as err:
        IntersectionConfig(**overrides)
    assert field in str(err.value)
    with pytest.raises(ValueError):
        IntersectionEnv(**overrides)


def test_unknown_override_is_rejected():
    with pytest.raises(ValueError, match="unknown IntersectionConfig field"):
        IntersectionEnv(oops=1.0)


def test_config_is_an_omegaconf_structured_config():
    schema = OmegaConf.structured(IntersectionConfig)
    cfg = OmegaConf.merge(schema, {"ood_speed": 15.0, "scenario_weights": [1.0, 3.0]})
    obj = OmegaConf.to_object(cfg)
    assert isinstance(obj, IntersectionConfig) and obj.ood_speed == 15.0
    env = IntersectionEnv(cfg, batch_size=[2])  # a DictConfig is accepted too
    assert env.config.scenario_weights == [1.0, 3.0]
    with pytest.raises(ValueError, match="env.stop_probability"):
        OmegaConf.to_object(OmegaConf.merge(schema, {"stop_probability": 2.0}))
    # all fields have a default (the paper's numbers or documented choices)
    assert all(f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
               for f in dataclasses.fields(IntersectionConfig))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    ood=st.one_of(st.none(), st.floats(10.0, 20.0)),
    n_min=st.integers(0, 4),
    w_single=st.floats(0.0, 1.0),
    stop_p=st.floats(0.0, 1.0),
)
def test_observations_stay_in_bounds(seed, ood, n_min, w_single, stop_p):
    env = IntersectionEnv(
        batch_size=[16], seed=seed, ood_speed=ood, n_vehicles_min=n_min,
        scenario_weights=[w_single, 1.0], stop_probability=stop_p,
    )
    g = torch.Generator().manual_seed(seed)
    td = env.reset()
    for _ in range(40):
        scores = torch.where(td["action_mask"][:, :6], torch.rand(16, 6, generator=g), torch.full((16, 6), -1.0))
        td["action"] = scores.argmax(-1)
        out, td = env.step_and_maybe_reset(td)
        obs = out["next", "observation"]
        assert obs.dtype == torch.float32 and torch.isfinite(obs).all()
        assert (obs.abs() <= 1.0).all()
        # an empty slot is all -1, an occupied slot has an in-range speed (never the -1 code)
        occ = out["next", "action_mask"][:, 2:6]
        slots = obs[:, 3:].reshape(16, 4, 6)
        assert (slots[~occ] == -1).all() and (slots[occ][:, 4] >= 0).all()


def test_render_returns_an_image_and_gif(tmp_path):
    env = IntersectionEnv(batch_size=[2], seed=1, n_vehicles_min=4)
    td = env.reset()
    frames = []
    for k in range(3):
        frames.append(env.render(index=1, text=f"give way, c_v = 0.{k}"))
        td["action"] = torch.tensor([1, 1])
        td = env.step(td)["next"].clone()
    img = frames[0]
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape[0] >= 200 and img.shape[1] >= 200
    colors = np.unique(img.reshape(-1, 3), axis=0)
    assert len(colors) > 10 and img.std() > 10
    # the ego (blue) and the other vehicles (red/orange) are drawn
    assert ((img[..., 2] > 150) & (img[..., 0] < 80)).sum() > 20
    assert ((img[..., 0] > 200) & (img[..., 2] < 80)).sum() > 20
    assert not np.array_equal(frames[0], frames[2])
    with pytest.raises(ValueError, match="index=2"):
        env.render(index=2)
    path = save_gif(frames, str(tmp_path / "ep.gif"), fps=4)
    import imageio.v3 as iio

    back = iio.imread(path, index=None)
    assert back.shape[0] == 3


def test_gymnasium_registration_and_checker():
    from gymnasium.utils.env_checker import check_env

    E.register_gym()  # idempotent
    env = gym.make(E.GYM_ID)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert obs["observation"].shape == (27,) and obs["action_mask"].shape == (7,)
    for _ in range(30):
        a = env.action_space.sample()
        assert a < 7 and info["action_mask"][a] and obs["action_mask"][6] == 1
        obs, r, term, trunc, info = env.step(a)
        if term or trunc:
            obs, info = env.reset()
    env.close()


def test_gym_rejects_masked_actions_and_renders():
    env = gym.make(E.GYM_ID, render_mode="rgb_array", n_vehicles_min=1, n_vehicles_max=1)
    obs, info = env.reset(seed=0)
    assert list(obs["action_mask"]) == [1, 1, 1, 0, 0, 0, 1]
    with pytest.raises(ValueError, match="masked"):
        env.step(5)
    obs, r, term, trunc, info = env.step(6)  # the fallback is accepted
    assert env.render().shape[2] == 3
    seen = {int(env.action_space.sample()) for _ in range(200)}
    assert seen == {0, 1, 2, 6}
