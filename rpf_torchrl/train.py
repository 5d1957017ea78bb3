"""The off-policy training loop of the paper (Algorithm 1), for the RPF ensemble and the DQN baseline.

exploring actor on the batched env (``env.step_and_maybe_reset``, what TorchRL's ``Collector`` does, with
the carried state the trainer's own so that checkpoints hold it) -> :class:`~rpf_torchrl.data.BootstrapReplayBuffer`
(with the frozen prior's values of every member at s and s', so no update runs the prior network)
-> one update of every member per collected environment step (after ``learning_starts``)
-> ``HardUpdate`` of the target -> evaluation every ``evaluation.interval`` steps on the fixed test
set -> TorchRL logger (``train/``, ``eval/``, ``time/`` metrics) -> atomic checkpoint.

A run trains a *population* of seeds in lockstep (``training.seeds``; a single run is a population of
one, the same code): see :class:`Trainer`. Each seed writes its own run folder, exactly as if trained alone.

A run folder holds:

* ``metrics.csv`` — one row per evaluation (``step`` and every ``eval/`` metric), rewritten atomically;
* ``train_log.csv`` — one row per ``logger.log_interval`` steps (``train/`` and ``time/`` metrics);
* ``agent.pt`` — the networks only (small), with the config, for :mod:`rpf_torchrl.evaluation`;
* ``snapshots/<step>/agent.pt`` — the same file as it was at each step of ``training.snapshot_steps``;
* ``checkpoint/`` — everything needed to resume exactly (networks, target, optimiser, replay buffer,
  counters, every RNG, the environments' state and the carried current step), as versioned folders
  and an atomic pointer (:class:`~rpf_torchrl.checkpoint.CheckpointStore`: tensors + JSON, no pickle);
* the TorchRL logger's own files under ``logs/`` (always relative to the run folder);
* ``.lock`` — held while a run trains in the folder (a second run refuses).

Every RNG of a run is seeded in :func:`seed_everything`; the same config and seed give the same numbers,
and a run killed at any instant and resumed ends with the same metrics as one that was not. A resume
refuses a checkpoint written with another config (all keys but
:data:`~rpf_torchrl.checkpoint.RESUMABLE_KEYS`), and a non-finite loss or weight stops the run.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import random
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import EGreedyModule
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from rpf_torchrl.checkpoint import (
    CheckpointError,
    CheckpointStore,
    ResumeError,
    RunFolderError,
    RunLock,
    check_resume_config,
    config_changes,
    check_run_layout,
    load_state,
    refuse_links,
    remove_temporaries,
    replacing,
    restore_csv_scalars,
    save_state,
)
from rpf_torchrl.config import AgentConfig, Config, run_name, to_config
from rpf_torchrl.data import PopulationReplayBuffer
from rpf_torchrl.envs import IntersectionEnv, SampleEnsembleMember
from rpf_torchrl.factory import SEED_OFFSETS, make_network  # re-exported: rpf_torchrl.train.make_network
from rpf_torchrl.modules import (
    EnsembleQNetwork,
    GroupedRNG,
    make_dqn_actor,
    make_thompson_actor,
)
from rpf_torchrl.modules.ensemble import slice_members
from rpf_torchrl.objectives import make_loss_and_updater, update_step

log = logging.getLogger(__name__)

#: What the replay buffer stores of each transition (the actors' Q-values and c_v are not kept).
REPLAY_KEYS = (
    "observation", "action_mask", "action",
    ("next", "observation"), ("next", "action_mask"), ("next", "reward"),
    ("next", "done"), ("next", "terminated"), ("next", "truncated"),
)

#: The frozen prior p(s; θ̂_k) of every member at s and s', stored at insertion (RPF): no update runs
#: the prior network. Stored ``[K, A]`` per transition; the loss reads the row's own member, ``[A]``.
PRIOR_KEYS = ("prior_value", ("next", "prior_value"))

#: What the loss reads of a sampled batch (the buffer gathers only these).
LOSS_KEYS = (
    "observation", "action",
    ("next", "observation"), ("next", "action_mask"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
)

def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global RNGs (the env, buffer and member sampler have their own)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def make_env(cfg: Config, *, num_envs: int, seeds: list[int]) -> TransformedEnv:
    """The training environment: the batched simulator (``num_envs`` rows per seed, one row group and
    generator per seed), the episode-return tracker and, for Thompson sampling, the per-episode ensemble
    member ``ensemble_index`` (one generator per seed)."""
    env = TransformedEnv(
        IntersectionEnv(cfg.env, batch_size=[num_envs * len(seeds)],
                        seed=[s + SEED_OFFSETS["env"] for s in seeds]),
        RewardSum(in_keys=["reward"], out_keys=["episode_reward"]),
    )
    if cfg.agent.exploration == "thompson":
        env.append_transform(
            SampleEnsembleMember(num_members=cfg.agent.num_members,
                                 seed=[s + SEED_OFFSETS["member"] for s in seeds])
        )
    return env


def make_actor(net: EnsembleQNetwork, agent: AgentConfig, *, seeds: list[int] | None = None):
    """The exploration policy: Thompson (RPF) or epsilon-greedy (DQN; with ``seeds``, one RNG stream per
    seed of the population); returns ``(actor, egreedy)``."""
    if agent.exploration == "thompson":
        return make_thompson_actor(net), None
    actor = make_dqn_actor(
        net, eps_init=agent.eps_init, eps_end=agent.eps_end, annealing_num_steps=agent.eps_annealing_steps,
        seeds=None if seeds is None else [s + SEED_OFFSETS["explore"] for s in seeds],
    )
    egreedy = next(m for m in actor.modules() if isinstance(m, EGreedyModule))
    return actor, egreedy


def make_replay_buffer(cfg: Config, *, seeds: list[int]) -> PopulationReplayBuffer:
    """The replay memories of a population (one per seed, each a BootstrapReplayBuffer of its seed, with
    per-member bootstrap masks) in one storage; a single run is a population of one."""
    keys = LOSS_KEYS + (PRIOR_KEYS if cfg.agent.prior_scale > 0 else ())
    return PopulationReplayBuffer(
        seeds=[s + SEED_OFFSETS["replay"] for s in seeds],
        capacity=cfg.training.replay_capacity,
        num_members=cfg.agent.num_members,
        p_add=cfg.agent.p_add,
        batch_size=cfg.agent.batch_size,
        sample_keys=keys,
        drop_truncated=cfg.training.timeouts == "drop",
        masks=cfg.agent.bootstrap_masks,
    )


def make_learner(net: EnsembleQNetwork, agent: AgentConfig, *, fused_adam: bool = True):
    """The member-aligned Double DQN loss, its ``HardUpdate`` and Adam over the trainable weights
    (``fused_adam``: ``training.fused_adam``)."""
    loss, updater, optim = make_loss_and_updater(
        net,
        gamma=agent.gamma,
        delta=agent.huber_delta,
        double_dqn=agent.double_dqn,
        target_update_interval=agent.target_update_interval,
        lr=agent.lr,
        fused_adam=fused_adam,
        target_action=agent.target_action,
        num_members=agent.num_members,
    )
    return loss, updater, optim


def resolve_run_dir(cfg: Config, run_dir: str | os.PathLike | None) -> Path:
    """The run folder: given, else Hydra's output folder, else ``outputs/<experiment>/<run_name>``
    (``<agent>_seed<seed>``; a population's folder ``<agent>_seeds<s0>-<s1>-..`` holds one
    ``<agent>_seed<s>`` folder per seed, see :func:`seed_dirs`)."""
    if run_dir is not None:
        return Path(run_dir)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path("outputs") / cfg.experiment_name / run_name(cfg.agent.name, cfg.seed, cfg.training.seeds)


def seed_dirs(cfg: Config, run_dir: Path) -> list[Path]:
    """Each seed's run folder: ``run_dir`` itself for a single run, ``run_dir/<agent>_seed<s>`` for a
    population (each laid out as a single run's)."""
    if not cfg.is_population:
        return [Path(run_dir)]
    return [Path(run_dir) / run_name(cfg.agent.name, s) for s in cfg.seeds]


def _write_csv_atomic(path: Path, rows: list[dict[str, Any]]) -> None:
    """Rewrite ``path`` whole, through a fresh temporary file (never through a link; see
    :func:`~rpf_torchrl.checkpoint.replacing`)."""
    fields: list[str] = []
    for row in rows:
        fields += [k for k in row if k not in fields]
    with replacing(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def single_run_config(cfg: Config, seed: int) -> Config:
    """The config of seed ``seed`` trained alone: what each seed of a population records in its run
    folder (``agent.pt``, checkpoint), so population and single runs mix."""
    return dataclasses.replace(cfg, seed=seed, training=dataclasses.replace(cfg.training, seeds=None))


def nonfinite_entries(data: TensorDict) -> list[str]:
    """``"<key> (n of m values)"`` for every floating-point entry of ``data`` holding NaN or infinite values."""
    found = []
    for key, value in data.items(include_nested=True, leaves_only=True):
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            bad = int((~torch.isfinite(value)).sum())
            if bad:
                found.append(f"{'/'.join(key) if isinstance(key, tuple) else key} ({bad} of {value.numel()} values)")
    return found


def check_finite_loss(loss: torch.Tensor, *, step: int, update: int, batch: TensorDict | None = None) -> None:
    """Stop training on a NaN or infinite loss, naming the step (a diverged run must not exit 0) and, given
    the sampled ``batch``, where the NaN came from: an observation, a reward or a stored prior value of the
    replay memory (the environment produced it), or none of them (the networks diverged)."""
    if not bool(torch.isfinite(loss).all()):
        where = f"non-finite loss {float(loss)} at step {step} (update {update})"
        # only what the memory stored (an update may add its own, derived, entries to the batch)
        stored = None if batch is None else batch.select(*LOSS_KEYS, *PRIOR_KEYS, strict=False)
        bad = nonfinite_entries(stored) if stored is not None else []
        if bad:
            raise FloatingPointError(f"{where}: the sampled transitions hold non-finite values in {', '.join(bad)}; "
                                     "they came from the environment (its observations or rewards), not from "
                                     "training: check the environment and its config (env.*)")
        if batch is not None:
            raise FloatingPointError(f"{where}, with every sampled observation and reward finite: training "
                                     "diverged; lower agent.lr or check the config")
        raise FloatingPointError(f"{where}: either a NaN or infinite observation or reward entered the replay "
                                 "memory (check the environment), or training diverged (lower agent.lr)")


def check_finite_network(net: torch.nn.Module, *, step: int) -> None:
    """Stop training when a weight (hence a Q-value) became NaN or infinite, naming the step."""
    for name, p in net.named_parameters():
        if not bool(torch.isfinite(p).all()):
            raise FloatingPointError(f"non-finite weights ({name}) at step {step}: the Q-values are not finite; "
                                     "training diverged (lower agent.lr), or a NaN or infinite observation or "
                                     "reward reached an update (check the environment)")


def flush_denormal_enabled() -> bool:
    """Whether subnormal floats are flushed to zero in this process (``torch.set_flush_denormal``, which
    has no getter: a subnormal times one is zero when flushing is on).

    :meth:`Trainer.run` turns flushing on while it trains and restores the setting after. Adam's moment
    estimates of weights that rarely get a gradient (units that are inactive on most states) decay by
    β1 = 0.9 per update through the subnormal range, where x86 arithmetic is many times slower: at the
    paper's scale the Adam step of an RPF population of 5 took 5.0 ms with them and 1.5 ms flushed. Their
    size is at most 1.2e-38, so an update they take part in is far below the last bit of any weight:
    resumed from the paper sweep's 100k-step checkpoint for 15k steps, the networks, targets, replay
    memory and metrics of all five seeds were bit for bit those without flushing; only subnormal entries
    of Adam's moments differed (0 instead of at most 1.2e-38).
    """
    return bool(torch.tensor(1e-40, dtype=torch.float32).mul(1.0).item() == 0.0)


def save_agent(path: Path, net: EnsembleQNetwork, cfg: Config, step: int) -> None:
    """Write the networks only (and the config that built them), atomically, through a fresh temporary
    file (never through a link; see :func:`~rpf_torchrl.checkpoint.replacing`)."""
    with replacing(path, "wb") as f:
        torch.save({"net": net.state_dict(), "config": asdict(cfg), "step": step}, f)


def _cat(states: list[dict]) -> dict:
    """The inverse of :func:`~rpf_torchrl.modules.ensemble.slice_members` (a seed's members or env rows): batched tensors
    concatenated along dim 0 in seed order, everything else taken from the first seed."""
    return {
        k: torch.cat([s[k] for s in states]) if isinstance(v, torch.Tensor) and v.dim() > 0 else v
        for k, v in states[0].items()
    }


def own_member(values_KMKA: torch.Tensor, num_members: int) -> torch.Tensor:
    """``[S K, M, K, A]`` per-member values of sampled transitions → ``[S K, M, A]``, row ``j`` keeping
    its own member's (``j mod K``): the prior of the member a member-aligned row trains."""
    SK, M, _, A = values_KMKA.shape
    k = (torch.arange(SK, device=values_KMKA.device) % num_members).view(SK, 1, 1, 1).expand(SK, M, 1, A)
    return values_KMKA.gather(2, k).squeeze(2)


def select_priors(batch: TensorDict, num_members: int, *, ensemble_mean: bool = False) -> TensorDict:
    """In place on a sampled member-aligned batch ``[S K, M]`` whose stored priors (:data:`PRIOR_KEYS`) are
    every member's, ``[S K, M, K, A]``: keep the row's own member's (:func:`own_member`); with
    ``ensemble_mean`` first add their mean at s', ``("next", "ensemble_prior_value")`` ``[S K, M, A]``, the
    mean prior of the row's seed's members (what ``target_action="ensemble"`` reads)."""
    if ensemble_mean:
        batch.set(("next", "ensemble_prior_value"), batch.get(PRIOR_KEYS[1]).mean(2))
    for key in PRIOR_KEYS:
        batch.set(key, own_member(batch.get(key), num_members))
    return batch


class Trainer:
    """Holds every piece of a run; :meth:`run` trains, evaluates, logs and checkpoints.

    A run trains S agents in lockstep (a population, ``training.seeds``; S = 1 for a single run — the
    same code): one network of S·K members (:meth:`EnsembleQNetwork.stack` of the per-seed networks,
    each initialised from its own seed), one environment batch of S × ``num_envs`` rows (a generator per
    seed), one replay buffer, member sampler and exploration stream per seed, one loss and Adam over the
    S·K members (the members share no weights and Adam is per coordinate, so this is S independent
    learners). Each seed writes its own run folder (:func:`seed_dirs`), exactly as if trained alone.
    """

    def __init__(self, cfg: Config, run_dir: Path):
        from rpf_torchrl.evaluation import TestSet

        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.seeds = cfg.seeds
        self.dirs = seed_dirs(cfg, self.run_dir)
        # a second run in any of these folders refuses here, before anything is built
        self.locks: list[RunLock] = []
        try:
            for d in dict.fromkeys([self.run_dir, *self.dirs]):
                if d != self.run_dir:
                    refuse_links(d)  # a seed's folder inside the population's: its own, not a link elsewhere
                try:
                    d.mkdir(parents=True, exist_ok=True)
                except OSError as e:
                    raise RunFolderError(f"cannot create the run folder {d} ({os.strerror(e.errno or 0)}): "
                                         "use a writable folder (hydra.run.dir=...)") from None
                self.locks.append(RunLock(d).acquire())
                if d == self.run_dir and cfg.training.resume:
                    # a folder of another layout (another agent's seeds, a single run in a population's
                    # folder or the reverse) is refused before anything is written in it
                    check_run_layout(self.run_dir, self.dirs, population=cfg.is_population, agent=cfg.agent.name)
            for d in self.dirs:
                refuse_links(d / "checkpoint")
                refuse_links(d / "snapshots", inside=True)  # agent files are written into snapshots/<step>/
                refuse_links(d / "logs")  # and every link inside it: _make_logger
                remove_temporaries(d, of=("metrics.csv", "train_log.csv", "agent.pt"))  # left by a kill
        except BaseException:
            self._release_locks()
            raise
        tcfg, acfg = cfg.training, cfg.agent
        S = len(self.seeds)
        torch.set_num_threads(tcfg.num_threads)
        seed_everything(cfg.seeds[0])

        self.env = make_env(cfg, num_envs=tcfg.num_envs, seeds=self.seeds)
        self.net = EnsembleQNetwork.stack([make_network(acfg, seed=s) for s in self.seeds])
        self.actor, self.egreedy = make_actor(self.net, acfg, seeds=self.seeds)
        self.replay = make_replay_buffer(cfg, seeds=self.seeds)
        self.loss, self.updater, self.optim = make_learner(self.net, acfg, fused_adam=cfg.training.fused_adam)
        # The state the next step starts from ([S n]): TorchRL's Collector keeps it privately, with no public
        # way to save or restore it, so the trainer steps the env itself (see _collect) and checkpoints it.
        self.carrier = self.env.reset()
        # TorchRL's Collector, which earlier versions stepped with, runs the policy once at construction to
        # find its output keys; so does the trainer, so that every earlier run's numbers stay the same (the
        # DQN's ε-greedy draws from its exploration stream there)
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            self.actor(self.carrier.copy())
        self.test_set = TestSet(cfg.env, cfg.evaluation)
        self.steps = 0  # environment steps of each seed
        self.updates = 0  # updates of each seed's members
        self.episodes = [0] * S
        self.eval_rows: list[list[dict[str, Any]]] = [[] for _ in self.seeds]
        self.train_rows: list[list[dict[str, Any]]] = [[] for _ in self.seeds]
        self._windows = [{"return": [], "success": [], "collision": [], "loss": []} for _ in self.seeds]
        self.wall_time = 0.0
        self.loggers: list = []
        self._logger_states: list = [None] * S
        self.checkpoints = [CheckpointStore(self.checkpoint_dir(i)) for i in range(S)]

    def _release_locks(self) -> None:
        for lock in self.locks:
            lock.release()

    # ------------------------------------------------------------------ per-seed state
    def _seed_state(self, i: int) -> dict[str, Any]:
        """Seed ``i``'s whole state, laid out as a single run of that seed (so either can resume it)."""
        K, n = self.cfg.agent.num_members, self.cfg.training.num_envs
        optim = self.optim.state_dict()
        optim["state"] = {p: slice_members(st, i, K) for p, st in optim["state"].items()}
        env_state = slice_members(self.env.base_env.state_dict(), i, n)  # seed i's n env rows
        extra = env_state.pop("_extra_state")  # one generator and decision phase per seed
        rng, phase = extra["rng_states"][i], extra["phases"][i]
        env_state["_extra_state"] = {**extra, "rng_state": rng, "rng_states": [rng], "phase": phase, "phases": [phase]}
        state = {
            "net": slice_members(self.net.state_dict(), i, K),
            "loss": slice_members(self.loss.state_dict(), i, K),
            "optim": optim,
            "updater_counter": self.updater.counter,
            "env": env_state,
            "carrier": self.carrier[i * n : (i + 1) * n].clone(),
            "counters": {"steps": self.steps, "updates": self.updates, "episodes": self.episodes[i]},
            "wall_time": self.wall_time,
            "eval_rows": self.eval_rows[i],
            "train_rows": self.train_rows[i],
            "window": self._windows[i],
            "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
            # the logger's counters and rows; its folder is always <run folder>/logs (not stored: a run folder moves)
            "logger": ({k: v for k, v in self.loggers[i].state_dict().items() if k != "log_dir"}
                       if self.loggers and self.loggers[i] is not None else None),
            "config": asdict(single_run_config(self.cfg, self.seeds[i])),
        }
        member = self._member_sampler()
        if member is not None:
            state["member_rng"] = member.get_extra_state()["generator_state"][i]
        if self.egreedy is not None:
            state["explore"] = {"eps": self.egreedy.eps.clone(), "rng_state": self._grouped_rng().get_extra_state()["rng_states"][i]}
        return state

    def _load_seed_states(self, states: list[dict[str, Any]]) -> None:
        """Restore every seed from its single-run-shaped state (the inverse of :meth:`_seed_state`)."""
        self.net.load_state_dict(_cat([s["net"] for s in states]))
        self.loss.load_state_dict(_cat([s["loss"] for s in states]))
        optim = states[0]["optim"]
        optim["state"] = {p: _cat([s["optim"]["state"][p] for s in states]) for p in optim["state"]}
        # Adam's moments come from the checkpoint, its settings (lr, the kernel) from this run's config:
        # load_state_dict would restore the saved ones, so a fork with a changed agent.lr would keep the old
        settings = [{k: v for k, v in g.items() if k != "params"} for g in self.optim.param_groups]
        self.optim.load_state_dict(optim)
        for group, own in zip(self.optim.param_groups, settings):
            group.update(own)
        self.updater.counter = states[0]["updater_counter"]
        env_state = _cat([s["env"] for s in states])
        extras = [s["env"]["_extra_state"] for s in states]
        env_state["_extra_state"] = {**extras[0], "rng_states": [e["rng_states"][0] for e in extras],
                                     "phases": [e["phases"][0] for e in extras]}
        self.env.base_env.load_state_dict(env_state)
        self.carrier = torch.cat([s["carrier"] for s in states])
        member = self._member_sampler()
        if member is not None:
            member.set_extra_state({"generator_state": [s["member_rng"] for s in states]})
        if self.egreedy is not None:
            self.egreedy.eps.copy_(states[0]["explore"]["eps"])
            self._grouped_rng().set_extra_state({"rng_states": [s["explore"]["rng_state"] for s in states]})
        c = states[0]["counters"]
        self.steps, self.updates = c["steps"], c["updates"]
        self.episodes = [s["counters"]["episodes"] for s in states]
        self.wall_time = states[0]["wall_time"]
        self.eval_rows = [s["eval_rows"] for s in states]
        self.train_rows = [s["train_rows"] for s in states]
        self._windows = [s["window"] for s in states]
        rng = states[0]["rng"]
        torch.set_rng_state(rng["torch"])
        np.random.set_state(rng["numpy"])
        random.setstate(rng["python"])
        self._logger_states = [s["logger"] for s in states]

    def _member_sampler(self) -> SampleEnsembleMember | None:
        return next((t for t in self.env.transform.modules() if isinstance(t, SampleEnsembleMember)), None)

    def _grouped_rng(self) -> GroupedRNG:
        return next(m for m in self.actor.modules() if isinstance(m, GroupedRNG))

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_dir(self, i: int = 0) -> Path:
        return self.dirs[i] / "checkpoint"

    def _fork_dirs(self) -> list[Path]:
        """Each seed's folder in ``training.fork_from``: laid out as this run's (a population's seed folders,
        or a single run's folder), or, for a single run, that seed's folder in a population's."""
        src = Path(self.cfg.training.fork_from).expanduser()
        if self.cfg.is_population or not (src / "checkpoint").is_dir():
            return [src / run_name(self.cfg.agent.name, s) for s in self.seeds]
        return [src]

    def _fork_stores(self) -> list[CheckpointStore]:
        dirs = self._fork_dirs()
        if any(d.resolve() == own.resolve() for d, own in zip(dirs, self.dirs)):
            raise ResumeError(f"training.fork_from={self.cfg.training.fork_from!r} is this run's own folder")
        return [CheckpointStore(d / "checkpoint") for d in dirs]

    def save_checkpoint(self) -> None:
        """Write a new checkpoint version of every seed (tensors + JSON, sealed with checksums) and publish
        each atomically; see :class:`~rpf_torchrl.checkpoint.CheckpointStore`."""
        def nbytes(tree: Any) -> int:
            if isinstance(tree, torch.Tensor):
                return tree.numel() * tree.element_size()
            if isinstance(tree, TensorDict):
                return nbytes(tree.to_dict())
            if isinstance(tree, dict):
                return sum(nbytes(v) for v in tree.values())
            return sum(nbytes(v) for v in tree) if isinstance(tree, (list, tuple)) else 64

        for i, store in enumerate(self.checkpoints):
            state = self._seed_state(i)

            def write(folder: Path, state: dict = state, i: int = i) -> None:
                save_state(state, folder)
                self.replay.dumps(i, folder / "replay")

            # what this version writes (the state, the filled part of the memory), with room for the metadata
            need = nbytes(state) + self.replay.dump_bytes(i) + (1 << 20)
            store.save(self.steps, write, need_bytes=need)

    def load_checkpoint(self) -> bool:
        """Restore every seed from the newest valid checkpoint in its folder (falling back, with a warning,
        past a corrupt one); False if no seed has one. Every seed must have one, of the same step, written
        with the same config (all but ``RESUMABLE_KEYS``)."""
        def first_line(e: BaseException) -> str:
            text = str(e).strip()
            return text.splitlines()[0][:200] if text else ""

        def step_of(state: Any, ckpt: Path) -> int:
            steps = state.get("counters", {}).get("steps") if isinstance(state, dict) else None
            if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
                raise CheckpointError(f"{ckpt / 'state.json'} holds no step count (counters.steps={steps!r})")
            return steps

        found = [store.load(load_state) for store in self.checkpoints]
        stores, changes = self.checkpoints, None  # changes: a fork's changed keys per seed
        if not any(found) and self.cfg.training.fork_from is not None:
            stores = self._fork_stores()
            found = [store.load(load_state) for store in stores]
            absent = [str(store.root.parent) for store, f in zip(stores, found) if f is None]
            if absent:
                raise ResumeError(f"training.fork_from={self.cfg.training.fork_from!r}: no checkpoint in "
                                  f"{', '.join(absent)} to start from")
            changes = []
        if not any(found):
            return False
        missing = [str(d) for d, f in zip(self.dirs, found) if f is None]
        if missing:
            have = [(d, f[1]) for d, f in zip(self.dirs, found) if f is not None]
            if all(len(stores[self.dirs.index(d)].versions()) == 1 for d, _ in have):
                # killed during the population's first round of saves (the seeds are saved one after the
                # other): the seeds saved so far hold one version each, the others none. The step all seeds
                # have is 0: every seed starts again from it (the same numbers), and the log says so
                log.warning("the population was stopped while writing its first checkpoints: %s hold one (%s), "
                            "%s none; every seed starts again from step 0 (the step they all have)",
                            ", ".join(str(d) for d, _ in have), ", ".join(c.name for _, c in have), ", ".join(missing))
                for store in self.checkpoints:
                    store.clear()
                return False
            raise ResumeError(f"no checkpoint in {', '.join(missing)} while the population's other seeds have one; "
                              "use another run folder or training.resume=false")
        steps = [step_of(state, ckpt) for state, ckpt in found]
        if len(set(steps)) > 1:
            # killed between two seeds' saves (they are written one after the other): every store keeps its
            # previous version, so all seeds resume at the step they all have
            common = min(steps)
            log.warning("the population's newest checkpoints are at steps %s (a save was interrupted); resuming "
                        "every seed from step %d", steps, common)
            warnings.warn(f"the population's newest checkpoints are at steps {steps} (a save was interrupted); "
                          f"resuming every seed from step {common}", RuntimeWarning, stacklevel=2)
            found = [store.load(load_state, max_step=common) for store in stores]
            if any(f is None for f in found):
                raise ResumeError(f"the population's checkpoints are at steps {steps} and not every seed has "
                                  f"one at step {common}: use another run folder or training.resume=false")
        states = [state for state, _ in found]
        for i, (state, ckpt) in enumerate(found):
            if not isinstance(state.get("config"), dict):
                raise CheckpointError(f"{ckpt / 'state.json'} holds no config")
            own = asdict(single_run_config(self.cfg, self.seeds[i]))
            if changes is None:
                check_resume_config(state["config"], own, source=ckpt)
            else:  # a fork: any key may differ (what differs is recorded); the shapes are checked below
                changes.append(config_changes(state["config"], own))
            steps = step_of(state, ckpt)
            if self.cfg.training.total_steps < steps:
                raise ResumeError(f"training.total_steps={self.cfg.training.total_steps} is below the step of the "
                                  f"checkpoint in {ckpt} ({steps}): raise it, or use training.resume=false")
        steps = {s["counters"]["steps"] for s in states}
        if len(steps) != 1:
            raise ResumeError(f"the population's checkpoints are at different steps {sorted(steps)}: "
                              f"{', '.join(str(c) for _, c in found)}")
        def check_like(saved: Any, ref: Any, where: str, ckpt: Path) -> None:
            # every tensor this run has must come back with its shape and dtype (a resealed, tampered file
            # would otherwise load, or fail deep inside torch, or only at the first update)
            if isinstance(ref, TensorDict):
                ref, saved = ref.to_dict(), saved.to_dict() if isinstance(saved, TensorDict) else saved
            if isinstance(ref, torch.Tensor):
                if not (isinstance(saved, torch.Tensor) and saved.shape == ref.shape and saved.dtype == ref.dtype):
                    got = (f"{list(saved.shape)} {saved.dtype}" if isinstance(saved, torch.Tensor)
                           else type(saved).__name__)
                    raise CheckpointError(f"{ckpt / 'tensors.pt'}: {where} is {got}, this run has "
                                          f"{list(ref.shape)} {ref.dtype}")
            elif isinstance(ref, dict):
                if not isinstance(saved, dict):
                    raise CheckpointError(f"{ckpt / 'state.json'}: {where} is a {type(saved).__name__}, not a dict")
                for k, v in ref.items():
                    if k not in saved:
                        raise CheckpointError(f"{ckpt / 'state.json'}: {where}/{k} is missing")
                    check_like(saved[k], v, f"{where}/{k}", ckpt)

        for i, (state, ckpt) in enumerate(found):
            ref = self._seed_state(i)  # this run's own state, as built: the shapes a checkpoint must have
            for part in ("net", "loss", "env", "carrier", "counters", "member_rng", "explore"):
                if part in ref:
                    check_like(state.get(part), ref[part], part, ckpt)
            # Adam's moments: parameter j's must have the shape of this seed's part of parameter j (checked
            # when the saved groups number the parameters as this run's do; an older one-group layout is
            # renumbered on load)
            saved_optim = state.get("optim")
            if not (isinstance(saved_optim, dict) and isinstance(saved_optim.get("state"), dict)
                    and isinstance(saved_optim.get("param_groups"), list)):
                raise CheckpointError(f"{ckpt / 'state.json'}: optim is not an optimiser state")
            groups = self.optim.param_groups
            if [len(g.get("params", [])) if isinstance(g, dict) else -1 for g in saved_optim["param_groups"]] == \
                    [len(g["params"]) for g in groups]:
                params = [p for g in groups for p in g["params"]]
                for j, moments in saved_optim["state"].items():
                    if not (isinstance(j, int) and 0 <= j < len(params) and isinstance(moments, dict)):
                        raise CheckpointError(f"{ckpt / 'state.json'}: optim/state has an entry {j!r} for no parameter")
                    own = slice_members({"p": params[j].detach()}, i, self.cfg.agent.num_members)["p"]
                    for name in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
                        if name in moments:
                            check_like(moments[name], own, f"optim/state/{j}/{name}", ckpt)
        try:
            self._load_seed_states(states)
        except Exception as e:  # noqa: BLE001 - a resealed checkpoint with wrong shapes or types: name it
            raise CheckpointError(f"the checkpoint {', '.join(str(c) for _, c in found)} does not fit this run "
                                  f"({type(e).__name__}: {first_line(e)})") from None
        # what this run stores per transition (the keys _store writes), so that a memory of another shape is
        # refused here rather than at the first write
        fake = self.env.fake_tensordict().reshape(-1)[0]
        shapes = {k: (fake.get(k).shape, fake.get(k).dtype) for k in REPLAY_KEYS}
        if self.net.prior is not None:
            with torch.no_grad():  # [S, K, A] of the frozen prior: what _store writes, per transition [K, A]
                p = self.net.prior_values(fake["observation"].expand(len(self.seeds), -1))
            shapes.update({k: (p.shape[1:], p.dtype) for k in PRIOR_KEYS})
        for i, (_, ckpt) in enumerate(found):
            try:
                self.replay.loads(i, ckpt / "replay", shapes=shapes)
            except Exception as e:  # noqa: BLE001 - any failure to read is a corrupt memory (e.g. a pickled sampler)
                raise CheckpointError(f"the replay memory in {ckpt / 'replay'} cannot be loaded "
                                      f"({type(e).__name__}: {first_line(e)})") from None
        if changes is not None:
            for i, (d, (_, ckpt)) in enumerate(zip(self.dirs, found)):
                record = {"forked_from": str(ckpt), "step": self.steps, "changed": changes[i]}
                with replacing(d / "fork.json", "w") as f:
                    json.dump(record, f, indent=1, default=str)
                log.info("forked from %s at step %d; changed: %s", ckpt, self.steps,
                         ", ".join(f"{k}={v[1]!r} (was {v[0]!r})" for k, v in changes[i].items()) or "nothing")
        # the files written after this checkpoint (by the run that was killed) are rewritten from it
        for i, d in enumerate(self.dirs):
            _write_csv_atomic(d / "metrics.csv", self.eval_rows[i])
            if self.train_rows[i]:
                _write_csv_atomic(d / "train_log.csv", self.train_rows[i])
        return True

    # ------------------------------------------------------------------ the loop
    def _make_logger(self, i: int, state: dict | None):
        """Seed ``i``'s TorchRL logger, always under ``<run folder>/logs``. Resumed (``state``): its counters
        are restored and the CSV files rewritten to the checkpoint's rows; fresh: stale CSV files are removed."""
        backend = self.cfg.logger.backend
        if backend == "none":
            return None
        if backend == "tensorboard":
            import importlib.util

            if importlib.util.find_spec("tensorboard") is None:
                raise ImportError("logger=tensorboard needs the tensorboard package: pip install -e '.[tensorboard]'")
        if backend == "csv":  # (which also refuses a link anywhere under logs/: the logger opens its files through links)
            restore_csv_scalars(self.dirs[i] / "logs", (state or {}).get("local", {}).get("scalars", {}))
        else:
            refuse_links(self.dirs[i] / "logs", inside=True)
        if state is not None:
            state = {**state, "log_dir": str(self.dirs[i]), "exp_name": "logs"}
        return get_logger(backend, logger_name=str(self.dirs[i]), experiment_name="logs", state_dict=state)

    def _log(self, i: int, row: dict[str, Any]) -> None:
        """Send a metrics row (``step`` and named metrics) to seed ``i``'s TorchRL logger."""
        if self.loggers[i] is not None:
            for k, v in row.items():
                if k != "step":
                    self.loggers[i].log_scalar(k, float(v), step=row["step"])

    def evaluate(self) -> list[dict[str, float]]:
        """Evaluate each seed's current greedy policy on the fixed test set (no confidence criterion)."""
        check_finite_network(self.net, step=self.steps)  # NaN weights would give NaN Q-values and c_v
        rows = []
        for i, d in enumerate(self.dirs):
            net = self.net.agent(i)
            episodes = self.test_set.run(net, cv_safe=math.inf)
            metrics = episodes.metrics(self.cfg.evaluation.cv_percentiles)
            # value calibration at every evaluation, so that a runaway shows in metrics.csv as it happens
            calibration = episodes.value_calibration(self.cfg.agent.gamma)
            metrics.update({k: calibration[k] for k in ("q0_mean", "return0_mean", "share_q_above_1")})
            row = {"step": self.steps, **{f"eval/{k}": v for k, v in metrics.items()}}
            self.eval_rows[i].append(row)
            _write_csv_atomic(d / "metrics.csv", self.eval_rows[i])
            self._log(i, row)
            save_agent(d / "agent.pt", net, single_run_config(self.cfg, self.seeds[i]), self.steps)
            rows.append(row)
        return rows

    @torch.no_grad()
    def _collect(self) -> TensorDict:
        """``steps_per_collect`` steps of every environment row with the exploring actor: ``[S n, T]``, as a
        TorchRL ``Collector`` batch (the actor writes its action into the carried state, then
        ``env.step_and_maybe_reset`` steps it and resets the rows that are done)."""
        steps = []
        with set_exploration_type(ExplorationType.RANDOM):
            for _ in range(self.cfg.training.steps_per_collect):
                data, self.carrier = self.env.step_and_maybe_reset(self.actor(self.carrier))
                steps.append(data)
        # one step per collection (Algorithm 1): the same TensorDict as stacking it, at half the cost
        return steps[0].unsqueeze(-1) if len(steps) == 1 else torch.stack(steps, -1)

    def _store(self, data: TensorDict) -> None:
        """Store a collector batch ``[S n, T]``: seed ``i``'s rows ``[i n, (i+1) n)`` go to its buffer,
        flattened as a single run's; with a prior, p(s) and p(s') of every member of the seed go along.
        With ``training.timeouts="keras_rl"`` each time-out's link to the next episode follows it; with
        ``"terminal"`` a time-out's last transition is stored as terminal (its target is its reward)."""
        S = len(self.seeds)
        stored = data.select(*REPLAY_KEYS)
        if self.cfg.training.timeouts == "terminal":
            nxt = stored.get("next")
            stored.set(("next", "terminated"), nxt.get("terminated") | nxt.get("truncated"))
        self._extend(stored.reshape(S, -1))
        if self.cfg.training.timeouts == "keras_rl":
            links, keep = self._timeout_links(data)
            if links is not None:
                self._extend(links.reshape(S, -1), keep=keep.reshape(S, -1))

    def _extend(self, data: TensorDict, keep: torch.Tensor | None = None) -> None:
        S = len(self.seeds)
        if self.net.prior is not None:
            obs = torch.stack([data["observation"], data["next", "observation"]], 1)  # [S, 2, nT, O]
            p = self.net.prior_values(obs.reshape(-1, obs.shape[-1]))  # seed-grouped rows
            p = p.view(S, 2, data.shape[1], *p.shape[1:])
            data.set(PRIOR_KEYS[0], p[:, 0])
            data.set(PRIOR_KEYS[1], p[:, 1])
        self.replay.extend(data, keep=keep)

    @torch.no_grad()
    def _timeout_links(self, data: TensorDict) -> tuple[TensorDict | None, torch.Tensor | None]:
        """What keras-rl's ``SequentialMemory`` adds after a time-out in the authors' code (the timed-out
        step is stored as non-terminal, then ``backward(0., terminal=False)`` appends the time-out state, whose
        successor in memory is the next episode's first state): the transitions ``(s_T, a, 0, s'_0)``, not
        terminal, ``[S n, T]``, and which rows are time-outs (``None, None`` when none is). ``a`` is the
        actor's action at ``s_T`` without exploration noise (Thompson: the episode's member's greedy action;
        ε-greedy: the greedy action, so that the link draws no random number and a seed in a population
        stays bit for bit the seed alone), where keras-rl's ``forward`` would explore."""
        nxt = data.get("next")
        timeout = nxt.get("truncated") & ~nxt.get("terminated")  # [S n, T, 1]
        if not bool(timeout.any()):
            return None, None
        following = {k: torch.cat([data.get(k)[:, 1:], self.carrier.get(k).unsqueeze(1)], 1)
                     for k in ("observation", "action_mask")}
        act_in = nxt.select("observation", "action_mask", *(("ensemble_index",) if "ensemble_index" in nxt.keys()
                                                              else ())).reshape(-1)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.actor(act_in)["action"].view_as(data.get("action"))
        flag = torch.zeros_like(timeout)
        links = TensorDict({
            "observation": nxt.get("observation"), "action_mask": nxt.get("action_mask"), "action": action,
            ("next", "observation"): following["observation"], ("next", "action_mask"): following["action_mask"],
            ("next", "reward"): torch.zeros_like(nxt.get("reward")),
            ("next", "done"): flag, ("next", "terminated"): flag, ("next", "truncated"): flag,
        }, batch_size=data.shape)
        return links, timeout.squeeze(-1)

    def _sample(self) -> TensorDict:
        """One member-aligned batch ``[S K, M]``: each seed's ``[K, M]`` from its own buffer (with
        ``agent.target_action="ensemble"``, also the mean of the seed's stored priors at s')."""
        batch = self.replay.sample()
        if self.net.prior is not None:
            select_priors(batch, self.cfg.agent.num_members, ensemble_mean=self.cfg.agent.target_action == "ensemble")
        return batch

    def _update(self, n: int) -> None:
        loss_td = None
        for _ in range(n):
            batch = self._sample()
            loss_td = update_step(batch, self.loss, self.optim, self.updater)
            self.updates += 1
            check_finite_loss(loss_td["loss"], step=self.steps, update=self.updates, batch=batch)
        if loss_td is not None:
            per_seed = loss_td["loss_per_member"].view(len(self.seeds), -1).sum(1).tolist()
            for w, v in zip(self._windows, per_seed):
                w["loss"].append(v)

    def _record_episodes(self, data: TensorDict) -> None:
        S = len(self.seeds)
        done_S = data["next", "done"].reshape(S, -1)
        if not bool(done_S.any()):
            return
        ret_S = data["next", "episode_reward"].reshape(S, -1)
        goal_S = data["next", "goal_reached"].reshape(S, -1)
        coll_S = data["next", "collision"].reshape(S, -1)
        for i in range(S):
            done = done_S[i]
            self.episodes[i] += int(done.sum())
            self._windows[i]["return"] += ret_S[i][done].tolist()
            self._windows[i]["success"] += goal_S[i][done].float().tolist()
            self._windows[i]["collision"] += coll_S[i][done].float().tolist()

    def _flush_train_log(self, steps_per_second: float) -> None:
        for i, (w, d) in enumerate(zip(self._windows, self.dirs)):
            row: dict[str, Any] = {"step": self.steps}
            if w["return"]:
                row["train/episode_return"] = float(np.mean(w["return"]))
                row["train/success_rate"] = float(np.mean(w["success"]))
                row["train/collision_rate"] = float(np.mean(w["collision"]))
            if w["loss"]:
                row["train/loss"] = float(np.mean(w["loss"]))
            row["train/episodes"] = self.episodes[i]
            row["train/updates"] = self.updates
            if self.egreedy is not None:
                row["train/epsilon"] = float(self.egreedy.eps)
            row["time/steps_per_second"] = steps_per_second
            row["time/elapsed_s"] = self.wall_time
            for v in w.values():
                v.clear()
            self.train_rows[i].append(row)
            _write_csv_atomic(d / "train_log.csv", self.train_rows[i])
            self._log(i, row)

    def run(self) -> list[dict[str, Any]] | dict[str, Any]:
        """Train to ``training.total_steps``; returns the last evaluation's metrics (a list, one per seed,
        for a population)."""
        tcfg, ecfg = self.cfg.training, self.cfg.evaluation
        flushing = flush_denormal_enabled()
        torch.set_flush_denormal(True)  # see flush_denormal_enabled: faster, and the same parameters
        try:
            return self._run(tcfg, ecfg)
        finally:
            torch.set_flush_denormal(flushing)
            self._release_locks()

    def _run(self, tcfg, ecfg) -> list[dict[str, Any]] | dict[str, Any]:
        resumed = tcfg.resume and self.load_checkpoint()
        if resumed:  # under Hydra this line lands in the run folder's <job name>.log (train.log)
            log.info("resumed from the checkpoint at step %d of %d", self.steps, tcfg.total_steps)
        self.loggers = [self._make_logger(i, self._logger_states[i] if resumed else None) for i in range(len(self.dirs))]
        if not resumed:
            for i, logger in enumerate(self.loggers):
                if logger is not None:
                    logger.log_hparams(OmegaConf.create(asdict(single_run_config(self.cfg, self.seeds[i]))))
        if not self.eval_rows[0]:
            self.evaluate()  # the untrained agents, at step 0
        stop_at = tcfg.total_steps if tcfg.stop_after_steps is None else min(tcfg.total_steps, tcfg.stop_after_steps)
        last_log_time, last_log_steps = time.perf_counter(), self.steps
        S = len(self.seeds)
        bar = tqdm(total=tcfg.total_steps, initial=self.steps, disable=not self.cfg.logger.progress_bar,
                   unit="step", dynamic_ncols=True)
        try:
            while self.steps < stop_at:
                t0 = time.perf_counter()
                data = self._collect()
                self._store(data)
                self._record_episodes(data)
                n_new = data.numel() // S  # per seed
                prev = self.steps
                self.steps += n_new
                if self.egreedy is not None:
                    self.egreedy.step(n_new)
                due = math.floor(max(0, self.steps - tcfg.learning_starts) * tcfg.updates_per_step)
                self._update(due - self.updates)
                self.wall_time += time.perf_counter() - t0
                bar.update(n_new)
                log_due = self.steps // self.cfg.logger.log_interval > prev // self.cfg.logger.log_interval
                if log_due:
                    now = time.perf_counter()
                    self._flush_train_log((self.steps - last_log_steps) / max(now - last_log_time, 1e-9))
                if self.steps // ecfg.interval > prev // ecfg.interval or self.steps >= tcfg.total_steps:
                    rows = self.evaluate()
                    bar.set_postfix(success="/".join(f"{r['eval/success_rate']:.2f}" for r in rows))
                if any(prev < s <= self.steps for s in tcfg.snapshot_steps):  # before the checkpoint: a resume redoes it
                    for i, d in enumerate(self.dirs):  # networks only, as agent.pt: <run>/snapshots/<step>/agent.pt
                        (d / "snapshots" / str(self.steps)).mkdir(parents=True, exist_ok=True)
                        save_agent(d / "snapshots" / str(self.steps) / "agent.pt", self.net.agent(i),
                                   single_run_config(self.cfg, self.seeds[i]), self.steps)
                if log_due:
                    last_log_time, last_log_steps = time.perf_counter(), self.steps  # windows exclude evaluations
                if (self.steps // tcfg.checkpoint_interval > prev // tcfg.checkpoint_interval
                        or self.steps >= tcfg.total_steps):
                    self.save_checkpoint()
        finally:
            bar.close()
        finals = []
        for i, d in enumerate(self.dirs):
            final = dict(self.eval_rows[i][-1])
            final.update(steps=self.steps, updates=self.updates, run_dir=str(d), seed=self.seeds[i])
            finals.append(final)
        return finals if self.cfg.is_population else finals[0]


def train(cfg: DictConfig | Config, run_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Validate the config (before anything is built), then train; returns the last evaluation's metrics
    (for a population, ``training.seeds``, a list with one entry per seed)."""
    config = to_config(cfg)
    trainer = Trainer(config, resolve_run_dir(config, run_dir))
    return trainer.run()


__all__ = [
    "PRIOR_KEYS",
    "select_priors",
    "REPLAY_KEYS",
    "SEED_OFFSETS",
    "Trainer",
    "flush_denormal_enabled",
    "make_actor",
    "make_env",
    "make_learner",
    "make_network",
    "make_replay_buffer",
    "resolve_run_dir",
    "save_agent",
    "own_member",
    "seed_dirs",
    "seed_everything",
    "single_run_config",
    "train",
]
