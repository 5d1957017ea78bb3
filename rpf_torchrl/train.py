"""The off-policy training loop of the paper (Algorithm 1), for the RPF ensemble and the DQN baseline.

collector (TorchRL ``Collector`` over the batched env) -> :class:`~rpf_torchrl.data.BootstrapReplayBuffer`
-> one update of every member per collected environment step (after ``learning_starts``)
-> ``HardUpdate`` of the target -> evaluation every ``evaluation.interval`` steps on the fixed test
set -> TorchRL logger (``train/``, ``eval/``, ``time/`` metrics) -> atomic checkpoint.

A run folder holds:

* ``metrics.csv`` — one row per evaluation (``step`` and every ``eval/`` metric), rewritten atomically;
* ``train_log.csv`` — one row per ``logger.log_interval`` steps (``train/`` and ``time/`` metrics);
* ``agent.pt`` — the networks only (small), with the config, for :mod:`rpf_torchrl.evaluation`;
* ``checkpoint/`` — everything needed to resume exactly (networks, target, optimiser, replay buffer,
  counters, every RNG, the environments' state and the collector's current step), as versioned folders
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
import math
import os
import random
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.modules import EGreedyModule
from torchrl.record.loggers import get_logger
from tqdm.auto import tqdm

from rpf_torchrl.checkpoint import (
    CheckpointError,
    CheckpointStore,
    ResumeError,
    RunLock,
    check_resume_config,
    load_state,
    restore_csv_scalars,
    save_state,
)
from rpf_torchrl.config import AgentConfig, Config, to_config
from rpf_torchrl.data import BootstrapReplayBuffer
from rpf_torchrl.envs import IntersectionEnv
from rpf_torchrl.modules import (
    EnsembleQNetwork,
    SampleEnsembleMember,
    make_dqn_actor,
    make_ensemble_value_module,
    make_thompson_actor,
)
from rpf_torchrl.objectives import make_loss_and_updater, update_step

#: What the replay buffer stores of each transition (the actors' Q-values and c_v are not kept).
REPLAY_KEYS = (
    "observation", "action_mask", "action",
    ("next", "observation"), ("next", "action_mask"), ("next", "reward"),
    ("next", "done"), ("next", "terminated"), ("next", "truncated"),
)

#: What the loss reads of a sampled batch (the buffer gathers only these).
LOSS_KEYS = (
    "observation", "action",
    ("next", "observation"), ("next", "action_mask"), ("next", "reward"), ("next", "done"), ("next", "terminated"),
)

#: Offsets of the derived seeds from the run's seed (one place for every RNG of a run).
SEED_OFFSETS = {"env": 0, "replay": 1, "member": 2}


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global RNGs (the env, buffer and member sampler have their own)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def make_env(cfg: Config, *, num_envs: int, seed: int) -> TransformedEnv:
    """The training environment: the batched simulator, the episode-return tracker and, for Thompson
    sampling, the per-episode ensemble member ``ensemble_index``."""
    env = TransformedEnv(
        IntersectionEnv(cfg.env, batch_size=[num_envs], seed=seed + SEED_OFFSETS["env"]),
        RewardSum(in_keys=["reward"], out_keys=["episode_reward"]),
    )
    if cfg.agent.exploration == "thompson":
        env.append_transform(
            SampleEnsembleMember(num_members=cfg.agent.num_members, seed=seed + SEED_OFFSETS["member"])
        )
    return env


def make_network(agent: AgentConfig) -> EnsembleQNetwork:
    """The ensemble Q-network of the agent (K=1, beta=0 for DQN)."""
    net = agent.network
    return EnsembleQNetwork(
        num_members=agent.num_members,
        prior_scale=agent.prior_scale,
        slot_hidden=list(net.slot_hidden),
        ego_hidden=net.ego_hidden,
        joint_hidden=net.joint_hidden,
        dueling=net.dueling,
    )


def make_actor(net: EnsembleQNetwork, agent: AgentConfig):
    """The exploration policy: Thompson (RPF) or epsilon-greedy (DQN); returns ``(actor, egreedy)``."""
    if agent.exploration == "thompson":
        return make_thompson_actor(net), None
    actor = make_dqn_actor(
        net, eps_init=agent.eps_init, eps_end=agent.eps_end, annealing_num_steps=agent.eps_annealing_steps
    )
    egreedy = next(m for m in actor.modules() if isinstance(m, EGreedyModule))
    return actor, egreedy


def make_replay_buffer(cfg: Config, *, seed: int) -> BootstrapReplayBuffer:
    """The shared replay memory with per-member bootstrap masks."""
    return BootstrapReplayBuffer(
        capacity=cfg.training.replay_capacity,
        num_members=cfg.agent.num_members,
        p_add=cfg.agent.p_add,
        batch_size=cfg.agent.batch_size,
        seed=seed + SEED_OFFSETS["replay"],
        sample_keys=LOSS_KEYS,
    )


def make_learner(net: EnsembleQNetwork, agent: AgentConfig):
    """The member-aligned Double DQN loss, its ``HardUpdate`` and Adam over the trainable weights."""
    loss, updater, optim = make_loss_and_updater(
        net,
        gamma=agent.gamma,
        delta=agent.huber_delta,
        double_dqn=agent.double_dqn,
        target_update_interval=agent.target_update_interval,
        lr=agent.lr,
    )
    return loss, updater, optim


def resolve_run_dir(cfg: Config, run_dir: str | os.PathLike | None) -> Path:
    """The run folder: given, else Hydra's output folder, else ``outputs/<experiment>/<agent>_seed<seed>``."""
    if run_dir is not None:
        return Path(run_dir)
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path("outputs") / cfg.experiment_name / f"{cfg.agent.name}_seed{cfg.seed}"


def _write_csv_atomic(path: Path, rows: list[dict[str, Any]]) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    fields: list[str] = []
    for row in rows:
        fields += [k for k in row if k not in fields]
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def check_finite_loss(loss: torch.Tensor, *, step: int, update: int) -> None:
    """Stop training on a NaN or infinite loss, naming the step (a diverged run must not exit 0)."""
    if not bool(torch.isfinite(loss).all()):
        raise FloatingPointError(f"non-finite loss {float(loss)} at step {step} (update {update}): training "
                                 "diverged; lower agent.lr or check the config")


def check_finite_network(net: torch.nn.Module, *, step: int) -> None:
    """Stop training when a weight (hence a Q-value) became NaN or infinite, naming the step."""
    for name, p in net.named_parameters():
        if not bool(torch.isfinite(p).all()):
            raise FloatingPointError(f"non-finite weights ({name}) at step {step}: the Q-values are not finite; "
                                     "training diverged, lower agent.lr or check the config")


def save_agent(path: Path, net: EnsembleQNetwork, cfg: Config, step: int) -> None:
    """Write the networks only (and the config that built them), atomically."""
    tmp = path.with_suffix(".tmp")
    torch.save({"net": net.state_dict(), "config": asdict(cfg), "step": step}, tmp)
    os.replace(tmp, path)


class Trainer:
    """Holds every piece of a run; :meth:`run` trains, evaluates, logs and checkpoints."""

    def __init__(self, cfg: Config, run_dir: Path):
        from rpf_torchrl.evaluation import TestSet

        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.lock = RunLock(self.run_dir).acquire()  # a second run in this folder refuses here, before building
        tcfg, acfg = cfg.training, cfg.agent
        torch.set_num_threads(tcfg.num_threads)
        seed_everything(cfg.seed)

        self.env = make_env(cfg, num_envs=tcfg.num_envs, seed=cfg.seed)
        self.net = make_network(acfg)
        self.actor, self.egreedy = make_actor(self.net, acfg)
        self.buffer = make_replay_buffer(cfg, seed=cfg.seed)
        self.loss, self.updater, self.optim = make_learner(self.net, acfg)
        self.collector = Collector(
            self.env,
            self.actor,
            frames_per_batch=tcfg.num_envs * tcfg.steps_per_collect,
            total_frames=-1,
            exploration_type=ExplorationType.RANDOM,
            split_trajs=False,
            auto_register_policy_transforms=False,
        )
        self.test_set = TestSet(cfg.env, cfg.evaluation)
        self.steps = 0
        self.updates = 0
        self.episodes = 0
        self.eval_rows: list[dict[str, Any]] = []
        self.train_rows: list[dict[str, Any]] = []
        self._window: dict[str, list[float]] = {"return": [], "success": [], "collision": [], "loss": []}
        self.wall_time = 0.0
        self.logger = None
        self.checkpoints = CheckpointStore(self.checkpoint_dir)

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoint"

    def state_dict(self) -> dict[str, Any]:
        return {
            "net": self.net.state_dict(),
            "loss": self.loss.state_dict(),
            "optim": self.optim.state_dict(),
            "updater_counter": self.updater.counter,
            "actor": self.actor.state_dict(),
            # TransformedEnv.state_dict() holds only the transforms: save the simulator's own state too
            "env": self.env.base_env.state_dict(),
            "env_transforms": self.env.transform.state_dict(),
            "carrier": self.collector._carrier.clone(),
            "counters": {"steps": self.steps, "updates": self.updates, "episodes": self.episodes},
            "wall_time": self.wall_time,
            "eval_rows": self.eval_rows,
            "train_rows": self.train_rows,
            "window": self._window,
            "rng": {
                "torch": torch.get_rng_state(),
                "numpy": np.random.get_state(),
                "python": random.getstate(),
            },
            # the logger's counters and rows; its folder is always <run folder>/logs (not stored: a run folder moves)
            "logger": ({k: v for k, v in self.logger.state_dict().items() if k != "log_dir"}
                       if self.logger is not None else None),
            "config": asdict(self.cfg),
        }

    def save_checkpoint(self) -> None:
        """Write a new checkpoint version (tensors + JSON, sealed with checksums) and publish it atomically;
        see :class:`~rpf_torchrl.checkpoint.CheckpointStore`."""
        def write(folder: Path) -> None:
            save_state(self.state_dict(), folder)
            self.buffer.dumps(folder / "replay")

        self.checkpoints.save(self.steps, write)

    def load_checkpoint(self) -> bool:
        """Restore the newest valid checkpoint (falling back, with a warning, past a corrupt one); False if
        there is none. Refuses a checkpoint written with another config (all but ``RESUMABLE_KEYS``)."""
        found = self.checkpoints.load(load_state)
        if found is None:
            return False
        state, ckpt = found
        check_resume_config(state["config"], asdict(self.cfg), source=ckpt)
        c = state["counters"]
        if self.cfg.training.total_steps < c["steps"]:
            raise ResumeError(f"training.total_steps={self.cfg.training.total_steps} is below the step of the "
                             f"checkpoint in {ckpt} ({c['steps']}): raise it, or use training.resume=false")
        self.net.load_state_dict(state["net"])
        self.loss.load_state_dict(state["loss"])
        self.optim.load_state_dict(state["optim"])
        self.updater.counter = state["updater_counter"]
        self.actor.load_state_dict(state["actor"])
        self.env.base_env.load_state_dict(state["env"])
        self.env.transform.load_state_dict(state["env_transforms"])
        self.collector._carrier.update(state["carrier"])
        try:
            self.buffer.loads(ckpt / "replay")
        except (ValueError, OSError, RuntimeError) as e:
            raise CheckpointError(f"the replay memory in {ckpt / 'replay'} cannot be loaded: {e}") from None
        self.steps, self.updates, self.episodes = c["steps"], c["updates"], c["episodes"]
        self.wall_time = state["wall_time"]
        self.eval_rows, self.train_rows, self._window = state["eval_rows"], state["train_rows"], state["window"]
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["python"])
        self._logger_state = state["logger"]
        # the files written after this checkpoint (by the run that was killed) are rewritten from it
        _write_csv_atomic(self.run_dir / "metrics.csv", self.eval_rows)
        if self.train_rows:
            _write_csv_atomic(self.run_dir / "train_log.csv", self.train_rows)
        return True

    # ------------------------------------------------------------------ the loop
    def _make_logger(self, state: dict | None):
        """The TorchRL logger, always under ``<run folder>/logs``. Resumed (``state``): its counters are
        restored and the CSV files rewritten to the checkpoint's rows; fresh: stale CSV files are removed."""
        backend = self.cfg.logger.backend
        if backend == "none":
            return None
        if backend == "tensorboard":
            import importlib.util

            if importlib.util.find_spec("tensorboard") is None:
                raise ImportError("logger=tensorboard needs the tensorboard package: pip install -e '.[tensorboard]'")
        if backend == "csv":
            restore_csv_scalars(self.run_dir / "logs", (state or {}).get("local", {}).get("scalars", {}))
        if state is not None:
            state = {**state, "log_dir": str(self.run_dir), "exp_name": "logs"}
        return get_logger(backend, logger_name=str(self.run_dir), experiment_name="logs", state_dict=state)

    def _log(self, row: dict[str, Any]) -> None:
        """Send a metrics row (``step`` and named metrics) to the TorchRL logger."""
        if self.logger is not None:
            for k, v in row.items():
                if k != "step":
                    self.logger.log_scalar(k, float(v), step=row["step"])

    def evaluate(self) -> dict[str, float]:
        """Evaluate the current greedy policy on the fixed test set (no confidence criterion)."""
        check_finite_network(self.net, step=self.steps)  # NaN weights would give NaN Q-values and c_v
        metrics = self.test_set.evaluate(self.net, cv_safe=math.inf)
        row = {"step": self.steps, **{f"eval/{k}": v for k, v in metrics.items()}}
        self.eval_rows.append(row)
        _write_csv_atomic(self.run_dir / "metrics.csv", self.eval_rows)
        self._log(row)
        save_agent(self.run_dir / "agent.pt", self.net, self.cfg, self.steps)
        return row

    def _update(self, n: int) -> None:
        for _ in range(n):
            loss_td = update_step(self.buffer, self.loss, self.optim, self.updater)
            self.updates += 1
            check_finite_loss(loss_td["loss"], step=self.steps, update=self.updates)
        if n:
            self._window["loss"].append(float(loss_td["loss"].detach()))

    def _record_episodes(self, data: TensorDict) -> None:
        done = data["next", "done"].squeeze(-1)
        if not bool(done.any()):
            return
        self.episodes += int(done.sum())
        self._window["return"] += data["next", "episode_reward"][done].squeeze(-1).tolist()
        self._window["success"] += data["next", "goal_reached"][done].squeeze(-1).float().tolist()
        self._window["collision"] += data["next", "collision"][done].squeeze(-1).float().tolist()

    def _flush_train_log(self, steps_per_second: float) -> dict[str, float]:
        w = self._window
        row: dict[str, Any] = {"step": self.steps}
        if w["return"]:
            row["train/episode_return"] = float(np.mean(w["return"]))
            row["train/success_rate"] = float(np.mean(w["success"]))
            row["train/collision_rate"] = float(np.mean(w["collision"]))
        if w["loss"]:
            row["train/loss"] = float(np.mean(w["loss"]))
        row["train/episodes"] = self.episodes
        row["train/updates"] = self.updates
        if self.egreedy is not None:
            row["train/epsilon"] = float(self.egreedy.eps)
        row["time/steps_per_second"] = steps_per_second
        row["time/elapsed_s"] = self.wall_time
        for v in w.values():
            v.clear()
        self.train_rows.append(row)
        _write_csv_atomic(self.run_dir / "train_log.csv", self.train_rows)
        self._log(row)
        return row

    def run(self) -> dict[str, Any]:
        tcfg, ecfg = self.cfg.training, self.cfg.evaluation
        try:
            return self._run(tcfg, ecfg)
        finally:
            self.lock.release()

    def _run(self, tcfg, ecfg) -> dict[str, Any]:
        resumed = tcfg.resume and self.load_checkpoint()
        self.logger = self._make_logger(getattr(self, "_logger_state", None) if resumed else None)
        if self.logger is not None and not resumed:
            self.logger.log_hparams(OmegaConf.create(asdict(self.cfg)))
        if not self.eval_rows:
            self.evaluate()  # the untrained agent, at step 0
        stop_at = tcfg.total_steps if tcfg.stop_after_steps is None else min(tcfg.total_steps, tcfg.stop_after_steps)
        last_log_time, last_log_steps = time.perf_counter(), self.steps
        bar = tqdm(total=tcfg.total_steps, initial=self.steps, disable=not self.cfg.logger.progress_bar,
                   unit="step", dynamic_ncols=True)
        try:
            collect = iter(self.collector)
            while self.steps < stop_at:
                t0 = time.perf_counter()
                data = next(collect).reshape(-1)
                self.buffer.extend(data.select(*REPLAY_KEYS))
                self._record_episodes(data)
                n_new = data.numel()
                prev = self.steps
                self.steps += n_new
                if self.egreedy is not None:
                    self.egreedy.step(n_new)
                due = math.floor(max(0, self.steps - tcfg.learning_starts) * tcfg.updates_per_step)
                self._update(due - self.updates)
                self.wall_time += time.perf_counter() - t0
                bar.update(n_new)
                if self.steps // self.cfg.logger.log_interval > prev // self.cfg.logger.log_interval:
                    now = time.perf_counter()
                    sps = (self.steps - last_log_steps) / max(now - last_log_time, 1e-9)
                    self._flush_train_log(sps)
                if self.steps // ecfg.interval > prev // ecfg.interval or self.steps >= tcfg.total_steps:
                    row = self.evaluate()
                    bar.set_postfix(success=f"{row['eval/success_rate']:.2f}")
                if self.steps // self.cfg.logger.log_interval > prev // self.cfg.logger.log_interval:
                    last_log_time, last_log_steps = time.perf_counter(), self.steps  # windows exclude evaluations
                if (self.steps // tcfg.checkpoint_interval > prev // tcfg.checkpoint_interval
                        or self.steps >= tcfg.total_steps):
                    self.save_checkpoint()
        finally:
            bar.close()
            self.collector.shutdown()
        final = dict(self.eval_rows[-1])
        final["steps"] = self.steps
        final["updates"] = self.updates
        final["run_dir"] = str(self.run_dir)
        return final


def train(cfg: DictConfig | Config, run_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """Validate the config (before anything is built), then train; returns the last evaluation's metrics."""
    config = to_config(cfg)
    trainer = Trainer(config, resolve_run_dir(config, run_dir))
    return trainer.run()


__all__ = [
    "REPLAY_KEYS",
    "SEED_OFFSETS",
    "Trainer",
    "make_actor",
    "make_env",
    "make_learner",
    "make_network",
    "make_replay_buffer",
    "resolve_run_dir",
    "save_agent",
    "seed_everything",
    "train",
]
