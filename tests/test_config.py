"""Config composition: paper defaults, the dqn variant, and bad values rejected before training."""

import dataclasses
import math
import re
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException, HydraException
from omegaconf.errors import ValidationError

from rpf_torchrl.config import Config, compose, to_config

CONF = Path(__file__).resolve().parent.parent / "conf"


def test_defaults_are_the_papers_numbers():
    cfg = to_config(compose())
    a, t, e = cfg.agent, cfg.training, cfg.evaluation
    assert (a.name, a.num_members, a.prior_scale, a.p_add, a.exploration) == ("rpf", 10, 1.0, 0.5, "thompson")
    assert (a.gamma, a.lr, a.batch_size, a.target_update_interval, a.huber_delta) == (0.99, 5e-4, 32, 20_000, 10.0)
    assert a.cv_safe == 0.2 and a.double_dqn and a.network.dueling
    assert list(a.network.slot_hidden) == [32, 16] and a.network.ego_hidden == 16 and a.network.joint_hidden == 64
    assert (t.total_steps, t.learning_starts, t.replay_capacity, t.updates_per_step) == (3_000_000, 50_000, 500_000, 1)
    assert (e.interval, e.num_episodes) == (50_000, 100)
    assert [float(v) for v in e.ood_speeds] == [float(v) for v in range(10, 21)]


def test_dqn_is_a_config_not_a_fork():
    a = to_config(compose(["agent=dqn"])).agent
    assert (a.num_members, a.prior_scale, a.p_add, a.exploration) == (1, 0.0, 1.0, "egreedy")
    assert (a.eps_init, a.eps_end, a.eps_annealing_steps) == (1.0, 0.05, 1_000_000)
    assert math.isinf(a.cv_safe)


def test_paper_preset_and_debug_training():
    cfg = to_config(compose(["experiment=paper"]))
    assert cfg.training.total_steps == 3_000_000 and cfg.experiment_name == "paper"
    dbg = to_config(compose(["training=debug"]))
    assert dbg.training.total_steps < 10_000


@pytest.mark.parametrize(
    "override, key",
    [
        ("agent.num_members=0", "agent.num_members"),
        ("agent.p_add=1.5", "agent.p_add"),
        ("agent.p_add=0", "agent.p_add"),
        ("agent.cv_safe=0", "agent.cv_safe"),
        ("agent.cv_safe=-0.1", "agent.cv_safe"),
        ("agent.lr=-1e-3", "agent.lr"),
        ("agent.gamma=1.5", "agent.gamma"),
        ("agent.name=ppo", "agent.name"),
        ("training.learning_starts=-1", "training.learning_starts"),
        ("training.checkpoint_interval=0", "training.checkpoint_interval"),
        ("evaluation.num_episodes=0", "evaluation.num_episodes"),
        ("logger.backend=wandb", "logger.backend"),
    ],
)
def test_out_of_range_values_name_the_key(override, key):
    cfg = compose([override])
    with pytest.raises(ValueError, match=re.escape(key)):
        to_config(cfg)


def test_wrong_type_is_rejected_at_compose_time():
    with pytest.raises((ValidationError, ConfigCompositionException, HydraException)):
        compose(["agent.num_members=ten"])


def test_unknown_agent_is_rejected_at_compose_time():
    with pytest.raises((ConfigCompositionException, HydraException), match="agent"):
        compose(["agent=ppo"])


def test_unknown_key_is_rejected():
    with pytest.raises((ConfigCompositionException, HydraException)):
        compose(["agent.not_a_key=1"])


def test_env_range_errors_come_through_the_config():
    with pytest.raises(ValueError, match=r"env\.stop_probability"):
        to_config(compose(["env.stop_probability=1.5"]))


def test_training_seed_must_differ_from_the_test_set_seed():
    with pytest.raises(ValueError, match="evaluation.seed"):
        to_config(compose(["seed=20200920"]))


def test_train_rejects_bad_config_before_building_anything(monkeypatch, tmp_path):
    import rpf_torchrl.train as train_mod

    def boom(*a, **k):  # pragma: no cover - must not be reached
        raise AssertionError("Trainer was built from an invalid config")

    monkeypatch.setattr(train_mod, "Trainer", boom)
    with pytest.raises(ValueError, match="agent.p_add"):
        train_mod.train(compose(["agent.p_add=2"]), run_dir=tmp_path)


def test_prior_joint_hidden_reaches_the_network_and_is_range_checked():
    from rpf_torchrl.factory import make_network

    cfg = to_config(compose(["agent.network.joint_hidden=128", "agent.network.prior_joint_hidden=64"]))
    net = make_network(cfg.agent, seed=0)
    assert net.f.joint_layer.weight.shape[-1] == 128 and net.prior.joint_layer.weight.shape[-1] == 64
    assert to_config(compose()).agent.network.prior_joint_hidden is None  # the authors': f's architecture
    with pytest.raises(ValueError, match=r"agent\.network\.prior_joint_hidden=0 is outside null or \[1, inf\)"):
        to_config(compose(["agent.network.prior_joint_hidden=0"]))


def test_target_action_reaches_the_loss_and_is_checked():
    from rpf_torchrl import config
    from rpf_torchrl.objectives.ensemble_dqn import TARGET_ACTIONS
    from rpf_torchrl.train import make_learner
    from rpf_torchrl.factory import make_network

    assert config.TARGET_ACTIONS == TARGET_ACTIONS
    assert to_config(compose()).agent.target_action == "member"  # the paper's per-member Double DQN
    cfg = to_config(compose(["agent.target_action=ensemble"]))
    loss, _, _ = make_learner(make_network(cfg.agent, seed=0), cfg.agent, fused_adam=False)
    assert loss.target_action == "ensemble" and loss.num_members == cfg.agent.num_members
    with pytest.raises(ValueError, match=r"agent\.target_action='mean' is outside \('member', 'ensemble'\)"):
        to_config(compose(["agent.target_action=mean"]))
    with pytest.raises(ValueError, match=r"agent\.target_action='ensemble'.*needs agent\.double_dqn=true"):
        to_config(compose(["agent.target_action=ensemble", "agent.double_dqn=false"]))


def test_every_yaml_key_has_a_comment():
    missing = []
    for path in CONF.rglob("*.yaml"):
        for i, line in enumerate(path.read_text().splitlines(), 1):
            stripped = line.strip()
            if not stripped or stripped.startswith("#") or stripped.startswith("- "):
                continue
            if re.match(r"^[\w./]+:", stripped) and "#" not in line:
                if stripped.endswith(":"):  # a mapping header (its children are commented)
                    continue
                missing.append(f"{path.relative_to(CONF)}:{i}: {stripped}")
    assert not missing, "yaml keys without a one-line comment:\n" + "\n".join(missing)


def test_config_schema_is_the_dataclass():
    assert isinstance(to_config(compose()), Config)


def test_the_schemas_defaults_are_the_default_yamls():
    """A config built from the dataclasses alone (``Config()``) is the one Hydra composes by default: no default
    lives in a yaml only."""
    composed, built = dataclasses.asdict(to_config(compose())), dataclasses.asdict(Config())

    def differences(a, b, path=""):
        if isinstance(a, dict):
            return [d for k in a for d in differences(a[k], b[k], f"{path}{k}.")]
        same = list(a) == list(b) if isinstance(a, (list, tuple)) else a == b
        return [] if same else [f"{path[:-1]}: yaml {a!r}, schema {b!r}"]

    assert differences(composed, built) == []


def test_a_misspelt_experiment_is_refused():
    with pytest.raises((ConfigCompositionException, HydraException), match="experiment/qiuck"):
        compose(["experiment=qiuck"])
    assert to_config(compose()).training.total_steps == 3_000_000  # no experiment: the defaults
    assert to_config(compose(["experiment=quick"])).experiment_name == "quick"


@pytest.mark.parametrize("override, message", [
    ("+agent.foo=1", "agent.foo is not a key of agent"),
    ("+foo=1", "foo is not a key of the config"),
    ("+agent.network.width=3", "agent.network.width is not a key of agent.network"),
    ("+env.speed=3", "env.speed is not a key of env"),
])
def test_added_unknown_keys_are_refused(override, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        to_config(compose([override]))


@pytest.mark.parametrize("override, key", [
    ("agent.lr=inf", "agent.lr=inf is not finite"),
    ("agent.lr=nan", "agent.lr=nan is not finite"),
    ("agent.gamma=nan", "agent.gamma=nan"),
    ("agent.cv_safe=nan", "agent.cv_safe=nan"),
    ("evaluation.ood_speeds=[10,inf]", "evaluation.ood_speeds"),
    ("env.ood_speed=inf", "env.ood_speed=inf"),
])
def test_non_finite_values_are_refused(override, key):
    with pytest.raises(ValueError, match=re.escape(key)):
        to_config(compose([override]))


def test_an_infinite_cv_safe_is_the_dqn_baseline():
    assert math.isinf(to_config(compose(["agent=dqn"])).agent.cv_safe)


@pytest.mark.parametrize("overrides, message", [
    (["agent.p_add=1e-9"], "training.replay_capacity=500000 is too small for agent.p_add=1e-09"),
    (["training=debug", "training.replay_capacity=1"], "training.replay_capacity=1 is too small"),
    (["training=debug", "training.replay_capacity=5", "training.learning_starts=0"],
     "training.replay_capacity=5 is too small"),
    (["training=debug", "training.learning_starts=0"], "training.learning_starts=0 is too small"),
    (["training=debug", "training.total_steps=601"],
     "training.total_steps=601 must be a multiple of training.num_envs * training.steps_per_collect = 50"),
    (["training=debug", "training.num_envs=7", "training.total_steps=600", "training.checkpoint_interval=700"],
     "training.total_steps=600 must be a multiple"),
    (["training=debug", "training.stop_after_steps=1"], "training.stop_after_steps=1 must be a multiple"),
])
def test_sizes_that_would_fail_later_are_refused_naming_the_keys(overrides, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        to_config(compose(overrides))


def test_shipped_presets_pass_the_size_checks():
    for overrides in ([], ["agent=dqn"], ["experiment=quick"], ["experiment=quick", "agent=dqn"],
                      ["training=debug"], ["training=debug", "agent=dqn"], ["experiment=paper"]):
        to_config(compose(overrides))
