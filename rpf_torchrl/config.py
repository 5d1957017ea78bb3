"""Dataclass schemas of every config group, registered in Hydra's ConfigStore.

The yaml files under ``conf/`` fill these schemas; OmegaConf checks the types at
compose time, and :func:`to_config` (called by :func:`rpf_torchrl.train.train`
before anything is built) runs each dataclass' ``__post_init__``, which checks
the ranges and names the offending key, e.g. ``agent.p_add=1.5 is outside (0, 1]``.

Groups: ``env`` (:class:`~rpf_torchrl.envs.IntersectionConfig`), ``agent``
(:class:`AgentConfig`: ``rpf`` or ``dqn``), ``training`` (:class:`TrainingConfig`),
``evaluation`` (:class:`EvaluationConfig`), ``logger`` (:class:`LoggerConfig`).

>>> from rpf_torchrl.config import AgentConfig
>>> AgentConfig(p_add=0.0)
Traceback (most recent call last):
...
ValueError: agent.p_add=0.0 is outside (0, 1]
"""

from __future__ import annotations

import importlib.util
import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any, List, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from rpf_torchrl.envs.config import IntersectionConfig

AGENTS = ("rpf", "dqn")
INITS = ("keras", "torch", "xavier_normal")  # rpf_torchrl.modules.ensemble.INITS (checked equal in the tests)
EXPLORATIONS = ("thompson", "egreedy")
MASK_MODES = ("transition", "position")  # rpf_torchrl.data.bootstrap.MASK_MODES (tested equal)
TARGET_ACTIONS = ("member", "ensemble")  # rpf_torchrl.objectives.ensemble_dqn.TARGET_ACTIONS (tested equal)
TIMEOUTS = ("drop", "bootstrap", "keras_rl", "terminal")  # what the replay memory keeps of a timed-out episode's end
LOGGERS = ("csv", "tensorboard", "none")


def _check(cond: bool, key: str, value: Any, allowed: str) -> None:
    if not cond:
        raise ValueError(f"{key}={value!r} is outside {allowed}")


@dataclass
class NetworkConfig:
    """The paper's Fig. 4 network (shared per-vehicle layers, ego dense, joint dense, dueling head)."""

    slot_hidden: List[int] = field(default_factory=lambda: [32, 16])
    ego_hidden: int = 16
    joint_hidden: int = 64
    prior_joint_hidden: Optional[int] = None  # the prior's joint width; None = joint_hidden (the authors')
    dueling: bool = True
    init: str = "torch"  # nn.Linear's, measured (issue 30); "keras" = the authors' Keras 2.3.1 init

    def __post_init__(self) -> None:
        _check(self.init in INITS, "agent.network.init", self.init, f"{INITS}")
        _check(len(self.slot_hidden) >= 1 and all(h >= 1 for h in self.slot_hidden),
               "agent.network.slot_hidden", list(self.slot_hidden), "non-empty lists of sizes >= 1")
        _check(self.ego_hidden >= 1, "agent.network.ego_hidden", self.ego_hidden, "[1, inf)")
        _check(self.joint_hidden >= 1, "agent.network.joint_hidden", self.joint_hidden, "[1, inf)")
        _check(self.prior_joint_hidden is None or self.prior_joint_hidden >= 1, "agent.network.prior_joint_hidden",
               self.prior_joint_hidden, "null or [1, inf)")


@dataclass
class AgentConfig:
    """The learner (paper Table II). ``rpf`` and ``dqn`` are two fillings of this schema."""

    name: str = "rpf"
    num_members: int = 10
    prior_scale: float = 1.0
    p_add: float = 0.5
    #: what a bootstrap mask belongs to: "transition" (Algorithm 1) or "position" (the authors' Keras memory,
    #: where once the memory is full every member sees every transition; BootstrapSampler's docstring)
    bootstrap_masks: str = "transition"
    exploration: str = "thompson"
    eps_init: float = 1.0
    eps_end: float = 0.05
    eps_annealing_steps: int = 1_000_000
    gamma: float = 0.99
    lr: float = 5e-4
    batch_size: int = 32
    huber_delta: float = 10.0
    double_dqn: bool = True
    #: who picks the Double DQN action at s' that member k's target evaluates: "member" (k's own online
    #: network, the paper III-G) or "ensemble" (the argmax of the members' mean online Q; an option)
    target_action: str = "member"
    target_update_interval: int = 20_000
    cv_safe: float = 0.2
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self) -> None:
        _check(self.name in AGENTS, "agent.name", self.name, f"{AGENTS}")
        _check(self.num_members >= 1, "agent.num_members", self.num_members, "[1, inf)")
        _check(self.prior_scale >= 0, "agent.prior_scale", self.prior_scale, "[0, inf)")
        _check(0 < self.p_add <= 1, "agent.p_add", self.p_add, "(0, 1]")
        _check(self.bootstrap_masks in MASK_MODES, "agent.bootstrap_masks", self.bootstrap_masks, f"{MASK_MODES}")
        _check(self.exploration in EXPLORATIONS, "agent.exploration", self.exploration, f"{EXPLORATIONS}")
        _check(0 <= self.eps_end <= self.eps_init <= 1, "agent.eps_init/eps_end",
               (self.eps_init, self.eps_end), "0 <= eps_end <= eps_init <= 1")
        _check(self.eps_annealing_steps >= 1, "agent.eps_annealing_steps", self.eps_annealing_steps, "[1, inf)")
        _check(0 <= self.gamma <= 1, "agent.gamma", self.gamma, "[0, 1]")
        _check(self.lr > 0, "agent.lr", self.lr, "(0, inf)")
        _check(self.batch_size >= 1, "agent.batch_size", self.batch_size, "[1, inf)")
        _check(self.huber_delta > 0, "agent.huber_delta", self.huber_delta, "(0, inf)")
        _check(self.target_action in TARGET_ACTIONS, "agent.target_action", self.target_action, f"{TARGET_ACTIONS}")
        if self.target_action == "ensemble" and not self.double_dqn:
            raise ValueError("agent.target_action='ensemble' picks the Double DQN action at s': it needs "
                             "agent.double_dqn=true")
        _check(self.target_update_interval >= 1, "agent.target_update_interval",
               self.target_update_interval, "[1, inf)")
        _check(self.cv_safe > 0, "agent.cv_safe", self.cv_safe, "(0, inf]")
        if self.exploration == "thompson" and self.num_members < 2:
            raise ValueError(f"agent.exploration='thompson' needs agent.num_members >= 2, got {self.num_members}")
        if isinstance(self.network, dict):  # built from a plain dict (not through OmegaConf)
            self.network = NetworkConfig(**self.network)


@dataclass
class TrainingConfig:
    """The training loop (Algorithm 1) and its bookkeeping."""

    total_steps: int = 3_000_000
    num_envs: int = 1
    steps_per_collect: int = 1
    learning_starts: int = 50_000
    replay_capacity: int = 500_000
    updates_per_step: float = 1.0
    checkpoint_interval: int = 100_000
    resume: bool = True
    stop_after_steps: Optional[int] = None
    num_threads: int = 1
    seeds: Optional[List[int]] = None
    snapshot_steps: List[int] = field(default_factory=list)  # steps at which to keep agent.pt in snapshots/<step>/
    #: a timed-out episode's end in the replay memory: "drop" (paper III-G: its last transition is not stored),
    #: "bootstrap" (stored, not terminal) or "keras_rl" (as the authors' keras-rl memory: stored, not terminal,
    #: plus a reward-0 transition from the time-out state to the next episode's first state; the highway code)
    #: or "terminal" (stored as terminal: what the authors' later intersection code does, its ``info`` being
    #: a dict, outputs/paper_sweep/keras_check/authors_code.md)
    timeouts: str = "drop"
    #: Adam's fused CPU kernel where a population stays bit for bit its seeds (make_optimizer); false: the
    #: single-tensor kernel everywhere, the numbers of the commits before it (787d046 and earlier) bit for bit
    fused_adam: bool = True
    #: another run's folder (a population's or a single run's) whose newest checkpoint of each seed this run
    #: starts from when its own folder has none: weights, optimiser, replay memory, environments, RNGs and
    #: the metrics so far; config keys may differ from that run's (the changes are logged and written to
    #: each seed's fork.json), shapes may not. An intervention at step N without re-running the first N steps
    fork_from: Optional[str] = None

    def __post_init__(self) -> None:
        if self.fork_from is not None:
            _check(bool(str(self.fork_from).strip()) and self.resume, "training.fork_from", self.fork_from,
                   "null or a run folder, with training.resume=true (a fork is a resume from another folder)")
        if self.seeds is not None:
            seeds = list(self.seeds)
            _check(len(seeds) >= 1 and len(set(seeds)) == len(seeds) and all(0 <= x < 2**31 for x in seeds),
                   "training.seeds", seeds, "null or a non-empty list of distinct seeds in [0, 2**31)")
        _check(self.total_steps >= 1, "training.total_steps", self.total_steps, "[1, inf)")
        _check(self.num_envs >= 1, "training.num_envs", self.num_envs, "[1, inf)")
        _check(self.steps_per_collect >= 1, "training.steps_per_collect", self.steps_per_collect, "[1, inf)")
        _check(self.learning_starts >= 0, "training.learning_starts", self.learning_starts, "[0, inf)")
        _check(self.replay_capacity >= 1, "training.replay_capacity", self.replay_capacity, "[1, inf)")
        _check(0 < self.updates_per_step <= MAX_UPDATES_PER_STEP, "training.updates_per_step",
               self.updates_per_step, f"(0, {MAX_UPDATES_PER_STEP}]")
        _check(self.checkpoint_interval >= 1, "training.checkpoint_interval", self.checkpoint_interval, "[1, inf)")
        _check(self.num_threads >= 1, "training.num_threads", self.num_threads, "[1, inf)")
        _check(self.timeouts in TIMEOUTS, "training.timeouts", self.timeouts, f"{TIMEOUTS}")
        batch = self.num_envs * self.steps_per_collect
        for key, value in (("total_steps", self.total_steps), ("stop_after_steps", self.stop_after_steps)):
            if value is not None and value % batch:
                raise ValueError(
                    f"training.{key}={value} must be a multiple of training.num_envs * training.steps_per_collect"
                    f" = {batch} (the collector steps in batches of {batch}; the run would stop at "
                    f"{-(-value // batch) * batch})"
                )
        if self.checkpoint_interval % batch:
            raise ValueError(
                f"training.checkpoint_interval={self.checkpoint_interval} must be a multiple of "
                f"training.num_envs * training.steps_per_collect = {batch} (checkpoints fall between collections)"
            )
        if self.stop_after_steps is not None:
            _check(self.stop_after_steps >= 1, "training.stop_after_steps", self.stop_after_steps, "[1, inf) or null")
        snaps = list(self.snapshot_steps)
        _check(all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x <= self.total_steps for x in snaps)
               and snaps == sorted(set(snaps)), "training.snapshot_steps", snaps,
               f"sorted, distinct steps in [1, training.total_steps={self.total_steps}]")
        off = [x for x in snaps if x % batch]
        if off:
            raise ValueError(
                f"training.snapshot_steps={snaps}: {off[0]} is not a multiple of training.num_envs * "
                f"training.steps_per_collect = {batch} (the run passes it at {-(-off[0] // batch) * batch})"
            )


@dataclass
class EvaluationConfig:
    """The fixed test set (paper Sect. IV) and the out-of-distribution sweep."""

    interval: int = 50_000
    num_episodes: int = 100
    seed: int = 20_200_920
    ood_speeds: List[float] = field(default_factory=lambda: [float(v) for v in range(10, 21)])
    cv_percentiles: List[float] = field(default_factory=lambda: [1.0, 10.0, 90.0, 99.0])
    suggest_margin: float = 1.333

    def __post_init__(self) -> None:
        _check(self.interval >= 1, "evaluation.interval", self.interval, "[1, inf)")
        _check(self.num_episodes >= 1, "evaluation.num_episodes", self.num_episodes, "[1, inf)")
        _check(self.seed >= 0, "evaluation.seed", self.seed, "[0, 2**63)")
        _check(all(v > 0 for v in self.ood_speeds), "evaluation.ood_speeds", list(self.ood_speeds), "(0, inf)")
        _check(all(0 <= p <= 100 for p in self.cv_percentiles), "evaluation.cv_percentiles",
               list(self.cv_percentiles), "[0, 100]")
        _check(self.suggest_margin >= 1, "evaluation.suggest_margin", self.suggest_margin, "[1, inf)")


@dataclass
class LoggerConfig:
    """Where the metrics go (TorchRL loggers) and how progress is shown."""

    backend: str = "csv"
    progress_bar: bool = True
    log_interval: int = 5_000

    def __post_init__(self) -> None:
        _check(self.backend in LOGGERS, "logger.backend", self.backend, f"{LOGGERS}")
        if self.backend == "tensorboard" and importlib.util.find_spec("tensorboard") is None:
            # refused here (to_config), before the run folder is built
            raise ValueError("logger.backend='tensorboard' (logger=tensorboard) needs the tensorboard package: "
                             "pip install -e '.[tensorboard]', or use logger=csv")
        _check(self.log_interval >= 1, "logger.log_interval", self.log_interval, "[1, inf)")


@dataclass
class Config:
    """The whole run."""

    env: IntersectionConfig = field(default_factory=IntersectionConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    seed: int = 0
    experiment_name: str = "default"

    def __post_init__(self) -> None:
        _check(0 <= self.seed < 2**31, "seed", self.seed, "[0, 2**31)")
        check_memory(self)  # sizes that could not be allocated are refused here, before anything is built
        for seed in self.seeds:
            if seed == self.evaluation.seed:
                raise ValueError(f"seed={seed} equals evaluation.seed: the test set must be disjoint from training")
        # every member needs a minibatch's worth of transitions, both in the memory and at the first update
        # (else sampling fails, or draws ~batch_size / p_add candidates per member: p_add=1e-9 would need TBs)
        a, t = self.agent, self.training
        share = t.replay_capacity * a.p_add
        if share < a.batch_size:
            raise ValueError(
                f"training.replay_capacity={t.replay_capacity} is too small for agent.p_add={a.p_add} and "
                f"agent.batch_size={a.batch_size}: each member's share (replay_capacity * p_add = {share:g}) "
                f"must be >= batch_size, i.e. replay_capacity >= {math.ceil(a.batch_size / a.p_add)}"
            )
        batch = t.num_envs * t.steps_per_collect
        first = min(t.replay_capacity, (t.learning_starts // batch + 1) * batch)  # transitions at the 1st update
        if first * a.p_add < a.batch_size:
            raise ValueError(
                f"training.learning_starts={t.learning_starts} is too small for agent.p_add={a.p_add} and "
                f"agent.batch_size={a.batch_size}: the first update would find about {first * a.p_add:g} "
                f"transitions per member; learning_starts must be >= {math.ceil(a.batch_size / a.p_add)}"
            )

    @property
    def seeds(self) -> list[int]:
        """The seeds this run trains: ``training.seeds`` (a population), else ``[seed]``."""
        return [self.seed] if self.training.seeds is None else list(self.training.seeds)

    @property
    def is_population(self) -> bool:
        return self.training.seeds is not None


def _bytes_text(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB", "PB", "EB"):
        if n < 1000 or unit == "EB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} EB"


def memory_estimate(cfg: "Config") -> dict[str, float]:
    """About how many bytes of memory a run of ``cfg`` needs, by the key that sizes each part: the replay
    memories (``training.replay_capacity``, x2 while a checkpoint copies them), the networks with their
    targets, frozen priors, gradients and Adam's moments (``agent.num_members``, ``agent.network.*``), one
    update's batch (``agent.batch_size``), the training environments (``training.num_envs``,
    ``training.steps_per_collect``) and the test set (``evaluation.num_episodes``, played all at once)."""
    a, t, e = cfg.agent, cfg.training, cfg.evaluation
    S, K, A, obs = len(cfg.seeds), a.num_members, 6, 27
    n = a.network
    slots, slot_in, ego_in = 4, 6, 3
    widths = [slot_in, *n.slot_hidden]

    def per_member(joint: int) -> int:  # one member's weights, with a joint layer of this width
        return (sum(i * o + o for i, o in zip(widths, widths[1:])) + ego_in * n.ego_hidden + n.ego_hidden
                + (slots * widths[-1] + n.ego_hidden) * joint + joint + joint * (A + 1) + A + 1)

    # f: weights, target, grad, Adam's 2 moments; plus the frozen prior
    weights = 5 * per_member(n.joint_hidden)
    if a.prior_scale > 0:
        weights += per_member(n.prior_joint_hidden or n.joint_hidden)
    # per transition: observation and next observation, masks, action, reward, flags, slot index, member
    # mask bits, and (with a prior) the prior's [K, A] at s and s'
    transition = 2 * obs * 4 + 2 * A + 8 + 4 + 4 + 8 + max(8, K) + (2 * K * A * 4 if a.prior_scale > 0 else 0)
    activations = (2 * slots * sum(n.slot_hidden) + 2 * n.ego_hidden + 2 * n.joint_hidden + 4 * (A + 1)) * 4
    decisions = math.ceil(cfg.env.max_time * 4) + 8  # 4 decisions per second (evaluation.max_decisions)
    return {
        "training.replay_capacity": 2.0 * S * t.replay_capacity * transition,
        "agent.num_members": 4.0 * S * K * weights,
        "agent.batch_size": 3.0 * S * K * a.batch_size * (transition + activations + 2 * obs * 4),
        "training.num_envs": 1.0 * S * t.num_envs * (t.steps_per_collect + 2) * (transition + 2048),
        "evaluation.num_episodes": 1.0 * e.num_episodes * (4096 + decisions * 64 + 4 * K * A * 4 + activations * K),
    }


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


#: the largest ``training.updates_per_step``: at 1 (the paper) a step is one update; above this bound a run
#: would do little but update (1e9 made the first collection hang for days without a word)
MAX_UPDATES_PER_STEP = 100


def check_memory(cfg: "Config", *, available: int | None = None) -> None:
    """Refuse a config whose :func:`memory_estimate` exceeds this machine's memory (``available``: its
    physical memory), naming the key of the largest part, the estimate and what there is."""
    available = _physical_memory() if available is None else available
    parts = memory_estimate(cfg)
    total = sum(parts.values())
    if available and total > available:
        key, biggest = max(parts.items(), key=lambda kv: kv[1])
        a, t, net = cfg.agent, cfg.training, cfg.agent.network
        members = f"agent.num_members={a.num_members}"
        what = {  # the keys that size the part, as set
            "training.replay_capacity": f"training.replay_capacity={t.replay_capacity} (with {members})",
            "agent.num_members": f"{members} (with agent.network.joint_hidden={net.joint_hidden}, ego_hidden="
                                 f"{net.ego_hidden}, slot_hidden={list(net.slot_hidden)})",
            "agent.batch_size": f"agent.batch_size={a.batch_size} (with {members})",
            "training.num_envs": f"training.num_envs={t.num_envs} (with training.steps_per_collect={t.steps_per_collect})",
            "evaluation.num_episodes": f"evaluation.num_episodes={cfg.evaluation.num_episodes} (with {members})",
        }[key]
        seeds = f", x {len(cfg.seeds)} seeds," if len(cfg.seeds) > 1 else ""
        raise ValueError(f"{what}{seeds} needs about {_bytes_text(biggest)} of memory (the run about "
                         f"{_bytes_text(total)}), more than this machine's {_bytes_text(available)}: lower it")


def run_name(agent: str, seed: int, seeds: Any = None) -> str:
    """A run folder's name: ``<agent>_seed<seed>``, or ``<agent>_seeds<s0>-<s1>-...`` for a population
    (``training.seeds``), whose folder holds one ``<agent>_seed<s>`` folder per seed. The Hydra resolver
    ``${rpf_run_name:${agent.name},${seed},${training.seeds}}`` of ``conf/config.yaml``.

    >>> run_name("rpf", 3), run_name("dqn", 0, [0, 1, 2])
    ('rpf_seed3', 'dqn_seeds0-1-2')
    """
    if seeds is None:
        return f"{agent}_seed{seed}"
    return f"{agent}_seeds" + "-".join(str(s) for s in seeds)


def register_configs() -> None:
    """Register every schema in Hydra's ConfigStore and the run-name resolver (idempotent)."""
    if not OmegaConf.has_resolver("rpf_run_name"):
        OmegaConf.register_new_resolver("rpf_run_name", run_name)
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="env", name="base_env", node=IntersectionConfig)
    cs.store(group="agent", name="base_agent", node=AgentConfig)
    cs.store(group="training", name="base_training", node=TrainingConfig)
    cs.store(group="evaluation", name="base_evaluation", node=EvaluationConfig)
    cs.store(group="logger", name="base_logger", node=LoggerConfig)


register_configs()


#: The only float keys that may be infinite (``agent.cv_safe=inf``: no confidence criterion, the DQN baseline).
INFINITE_OK = frozenset({"agent.cv_safe"})


def _check_keys_and_floats(values: Any, schema: Any, prefix: str = "") -> None:
    """Refuse keys the schema does not have (e.g. ``+agent.foo=1``) and NaN / infinite floats."""
    if isinstance(values, dict):
        if isinstance(schema, dict):
            unknown = [k for k in values if k not in schema]
            if unknown:
                where = prefix[:-1] or "the config"
                raise ValueError(f"{prefix}{unknown[0]} is not a key of {where} (known: {', '.join(schema)})")
        for k, v in values.items():
            _check_keys_and_floats(v, schema.get(k) if isinstance(schema, dict) else None, f"{prefix}{k}.")
    elif isinstance(values, list):
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{prefix[:-1]}={values!r} holds a non-finite value")
    elif isinstance(values, float) and not math.isfinite(values):
        key = prefix[:-1]
        if math.isnan(values) or key not in INFINITE_OK:
            raise ValueError(f"{key}={values!r} is not finite")


def to_config(cfg: DictConfig | Config) -> Config:
    """Turn a composed DictConfig into the typed :class:`Config`, checking every key and range."""
    if isinstance(cfg, Config):
        return cfg
    _check_keys_and_floats(OmegaConf.to_container(cfg, resolve=True), asdict(Config()))
    obj = OmegaConf.to_object(cfg)
    if not isinstance(obj, Config):
        raise TypeError(f"expected a config composed on the 'base_config' schema, got {type(obj).__name__}")
    return obj


def compose(overrides: Optional[List[str]] = None, config_name: str = "config") -> DictConfig:
    """Compose the project's config outside of a Hydra app (tests, notebooks)."""
    from pathlib import Path

    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    conf_dir = str(Path(__file__).resolve().parent.parent / "conf")
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=conf_dir, version_base="1.3"):
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))


__all__ = [
    "AgentConfig",
    "Config",
    "EvaluationConfig",
    "LoggerConfig",
    "NetworkConfig",
    "TrainingConfig",
    "compose",
    "register_configs",
    "run_name",
    "to_config",
]
