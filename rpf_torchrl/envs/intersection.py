"""The intersection environment of Hoel, Tram, Sjöberg (ITSC 2020) as a batched TorchRL ``EnvBase``."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from rpf_torchrl.envs import dynamics
from rpf_torchrl.envs.config import MAX_VEHICLES, SCENARIOS, IntersectionConfig

__all__ = [
    "IntersectionEnv",
    "N_ACTIONS",
    "FALLBACK_ACTION",
    "OBS_DIM",
    "ACTION_NAMES",
    "OBS_FEATURES",
]

#: number of learned (tactical) actions: take way, give way, follow car 1..4
N_ACTIONS = 6
#: the fallback a_safe (give way, no jerk limit, a_max = 10 m/s²); accepted by ``step`` but never sampled
FALLBACK_ACTION = 6
#: observation size: 3 ego features + 4 slots x 6 features
OBS_DIM = 3 + 6 * MAX_VEHICLES
ACTION_NAMES = ("take way", "give way", "follow car 1", "follow car 2", "follow car 3", "follow car 4", "fallback")
#: names of the 27 observation entries, in order
OBS_FEATURES = ("p_goal_e", "v_e", "a_e") + tuple(
    f"{name}_{j}" for j in range(1, MAX_VEHICLES + 1) for name in ("ps_e", "pc_e", "ps_o", "pc_o", "v_o", "a_o")
)

_N_UNIFORMS = 19
_V = 1 + MAX_VEHICLES
_SCRIPTED: dict = {}


def _backend_fn(name: str, backend: str):
    fn = getattr(dynamics, name)
    if backend == "eager":
        return fn
    key = (name, backend)
    if key not in _SCRIPTED:
        _SCRIPTED[key] = torch.jit.script(fn) if backend == "jit" else torch.compile(fn, dynamic=False)
    return _SCRIPTED[key]


def _make_config(config: Any, overrides: Mapping[str, Any]) -> IntersectionConfig:
    names = {f.name for f in dataclasses.fields(IntersectionConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown IntersectionConfig field(s) {unknown}; known fields: {sorted(names)}")
    if config is None:
        return IntersectionConfig(**overrides)
    if isinstance(config, IntersectionConfig):
        return dataclasses.replace(config, **overrides) if overrides else config
    if not isinstance(config, Mapping):  # e.g. an OmegaConf DictConfig
        from omegaconf import OmegaConf

        config = OmegaConf.to_container(config, resolve=True)
    fields = {**dict(config), **overrides}
    unknown = sorted(set(fields) - names)
    if unknown:
        raise ValueError(f"unknown IntersectionConfig field(s) {unknown}; known fields: {sorted(names)}")
    return IntersectionConfig(**fields)


class IntersectionEnv(EnvBase):
    """Batched intersection-crossing environment (Hoel, Tram, Sjöberg, ITSC 2020).

    The ego drives left→right through a single- or bi-directional crossing (chosen per
    episode) with ``N`` ∈ {1..4} other vehicles that follow the IDM and either stop at their
    stop line (1/4) or drive through (3/4), regardless of the ego. Every decision runs
    6 or 7 simulation steps of 0.04 s (schedule ``[6, 6, 6, 7]``: 4 decisions = 25 steps =
    1 s, i.e. 4 Hz on average); all ``B`` environments are simulated together in tensors.

    Args:
        config (IntersectionConfig, mapping or DictConfig, optional): the parameters; the
            paper's numbers are the defaults.

    Keyword Args:
        batch_size (sequence of int, optional): batch of environments, ``[]`` (default) or e.g. ``[64]``.
        seed (int or list of int, optional): seed of the env's own ``torch.Generator``; a list of S
            seeds splits the rows into S contiguous groups with a generator each, group g drawing the
            same episodes as an env of ``B / S`` rows seeded with ``seed[g]`` (population training).
        device (torch.device, optional): device of all tensors (default CPU).
        **overrides: fields of :class:`IntersectionConfig`, e.g. ``ood_speed=15.0``.

    Keys written by ``reset`` and ``step`` (``*B`` is the batch size):

    * ``"observation"`` ``[*B, 27]`` float32 in [-1, 1]: ``p^g_e/80, v_e/20, a_e/10`` then for slot
      j = 1..4 ``p^{s,j}_e/80, p^{c,j}_e/80, p^{s,j}_o/80, p^{c,j}_o/80, v^j_o/20, a^j_o/10``
      (scales in the config, values clamped); an empty slot is all −1. Slot j is the j-th
      generated vehicle; it keeps its slot for the whole episode (also after re-entering).
      ``p^s`` = front bumper → near edge of the other road's lane (the start of the intersection),
      ``p^c`` = centre → crossing point of the two lanes' centre lines.
    * ``"action_mask"`` ``[*B, 6]`` bool: legal learned actions (follow car j is False when slot j is empty).
    * ``"collision"``, ``"goal_reached"`` ``[*B, 1]`` bool: the episode's outcome so far.
    * ``("next", "reward")`` ``[*B, 1]`` float32: +1 at the goal, −1 at a collision, minus
      ``(j/j_max)² Δτ/τ_max`` summed over the decision's non-terminating simulation steps.
    * ``"done"``, ``"terminated"``, ``"truncated"`` ``[*B, 1]`` bool: goal/collision terminate,
      the 20 s timeout truncates (``terminated=False``).

    Keys read: ``"action"`` ``[*B]`` int64 in 0..6 by ``step`` (0 take way, 1 give way,
    2..5 follow car 1..4, 6 = :data:`FALLBACK_ACTION` a_safe); ``"_reset"`` ``[*B, 1]`` bool by
    ``reset`` (partial reset). An out-of-range action or a masked one raises ``ValueError``.
    The action spec is ``Categorical(7)`` whose mask is the current legal learned actions
    (fallback excluded), so ``rand_action`` samples legal learned actions only.

    Checkpointing: ``state_dict()`` holds all dynamic state as buffers plus the generator state
    and decision phase (``_extra_state``); ``load_state_dict`` resumes the identical trajectory.

    Examples:
        >>> env = IntersectionEnv(batch_size=[2], seed=0)
        >>> td = env.reset()
        >>> td["observation"].shape, td["action_mask"].shape
        (torch.Size([2, 27]), torch.Size([2, 6]))
        >>> td["action"] = torch.tensor([0, 1])
        >>> out = env.step(td)
        >>> out["next", "reward"].shape, out["next", "done"].shape
        (torch.Size([2, 1]), torch.Size([2, 1]))
        >>> bool((out["next", "observation"].abs() <= 1).all())
        True
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        config: IntersectionConfig | Mapping[str, Any] | None = None,
        *,
        batch_size: Optional[Sequence[int]] = None,
        seed: Optional[int] = None,
        device: Any = None,
        **overrides: Any,
    ) -> None:
        cfg = _make_config(config, overrides)
        batch_size = torch.Size([] if batch_size is None else batch_size)
        if any(b < 1 for b in batch_size):
            raise ValueError(f"batch_size={list(batch_size)} must have positive entries")
        device = torch.device("cpu") if device is None else torch.device(device)
        super().__init__(device=device, batch_size=batch_size)
        self.config = cfg
        self._nb = int(math.prod(batch_size)) if len(batch_size) else 1
        self._generators = [torch.Generator(device=device)]
        self._phase = 0
        self._schedule = [int(s) for s in cfg.substep_schedule]
        self._make_constants()
        self._make_state()
        self._make_specs()
        self._flat = len(batch_size) == 1
        self._step_fn = _backend_fn("decision_step", cfg.backend)
        self._obs_fn = _backend_fn("build_observation", "eager" if cfg.backend == "eager" else "jit")
        self._sample_fn = _backend_fn("sample_episodes", "eager" if cfg.backend == "eager" else "jit")
        self._set_seed(seed)

    # ------------------------------------------------------------------ setup
    def _make_constants(self) -> None:
        c = self.config
        dev = self.device
        inf = float("inf")
        ring = c.road_before + c.road_after
        f32 = dict(dtype=torch.float32, device=dev)
        consts = {
            "col_m": torch.tensor([0.0] + [1.0] * MAX_VEHICLES, **f32),
            "col_tb": torch.tensor([c.follow_behind_time_gap] + [0.0] * MAX_VEHICLES, **f32),
            "col_t": torch.tensor([c.ego_time_gap] + [c.other_time_gap] * MAX_VEHICLES, **f32)
            * math.sqrt(c.idm_accel),
            "col_wrap": torch.tensor([-inf] + [-c.road_after] * MAX_VEHICLES, **f32),
            "act_lo": torch.tensor([-c.ego_max_decel] * N_ACTIONS + [-c.fallback_max_decel], **f32),
            "act_hi": torch.tensor([c.ego_max_accel] * N_ACTIONS + [c.fallback_max_accel], **f32),
            "act_jl": torch.tensor([c.ego_max_jerk * c.sim_dt] * N_ACTIONS + [inf], **f32),
            "ego_scale": torch.tensor([1 / c.obs_distance_scale, 1 / c.obs_speed_scale, 1 / c.obs_accel_scale], **f32),
            "slot_scale": torch.tensor(
                [1 / c.obs_distance_scale] * 4 + [1 / c.obs_speed_scale, 1 / c.obs_accel_scale], **f32
            ),
        }
        w = torch.tensor(list(c.scenario_weights), dtype=torch.float64)
        consts["scen_cum"] = (torch.cumsum(w, 0) / w.sum()).to(**f32)
        consts["scen_code"] = torch.tensor([SCENARIOS.index(n) for n in c.scenarios], dtype=torch.int64, device=dev)
        for k, v in consts.items():
            self.register_buffer("_c_" + k, v, persistent=False)
        self._ring = ring
        self._half_extent = 0.5 * c.lane_width + 0.5 * c.vehicle_length
        self._step_floats = (
            c.max_sim_steps,
            c.sim_dt,
            ring,
            c.idm_min_gap,
            c.idm_accel,
            1.0 / (2.0 * math.sqrt(c.idm_accel * c.idm_decel)),
            c.idm_delta,
            c.stop_duration,
            c.idm_min_gap + 1.0,  # a stopping vehicle "stands at its line" within s0 + 1 m of it
            0.5 * (c.vehicle_length + c.vehicle_width),  # boxes at right angles overlap iff both |d| < (L+W)/2
            (c.sim_dt / c.max_time) / (c.ego_max_jerk * c.sim_dt) ** 2,
            self._half_extent,
        )
        self._sample_args = (
            c.n_vehicles_min,
            c.n_vehicles_max,
            c.lane_width,
            c.vehicle_length,
            c.goal_distance,
            c.ego_start_distance_min,
            c.ego_start_distance_max,
            c.other_start_distance_min,
            c.other_start_distance_max,
            c.min_spawn_gap,
            c.other_speed_min,
            c.other_speed_max,
            -1.0 if c.ood_speed is None else float(c.ood_speed),
            c.stop_probability,
            c.top_probability,
            c.ego_start_speed,
            c.ego_desired_speed,
            ring,
            c.other_max_decel,
            c.idm_accel,
            c.idm_delta,
        )

    #: names of the tensors returned by dynamics.sample_episodes, in order (all stored as buffers)
    _EPISODE_KEYS = (
        "scenario_B",
        "n_vehicles_B",
        "pos_BV",
        "vel_BV",
        "inv_v0_BV",
        "wait_dt_BV",
        "xl_BN",
        "active_BN",
        "from_top_BN",
        "stop_BN",
        "desired_BN",
        "sp_give_B1",
        "goal_pos_B1",
        "ego_tab_BAF",
        "ego_lead_BA",
        "prm_o_BFN",
        "lead_o_BN",
        "legal_BA",
    )
    #: names of the tensors updated by dynamics.decision_step, in order
    _STEP_KEYS = (
        "pos_BV",
        "vel_BV",
        "acc_BV",
        "wait_BV",
        "reward_B1",
        "collision_B1",
        "goal_B1",
        "terminated_B1",
        "truncated_B1",
        "done_B1",
        "sim_steps_B",
    )

    def _make_state(self) -> None:
        nb, dev = self._nb, self.device
        f = dict(dtype=torch.float32, device=dev)
        b = dict(dtype=torch.bool, device=dev)
        i = dict(dtype=torch.int64, device=dev)
        A, F, N = N_ACTIONS + 1, dynamics.N_PARAMS, MAX_VEHICLES
        bufs = {
            # dynamic state: [B, V] with column 0 = ego, 1..4 = slots 1..4
            "pos_BV": torch.zeros(nb, _V, **f),
            "vel_BV": torch.zeros(nb, _V, **f),
            "acc_BV": torch.zeros(nb, _V, **f),
            "wait_BV": torch.zeros(nb, _V, **f),
            # per-episode constants (see dynamics.sample_episodes)
            "scenario_B": torch.zeros(nb, **i),
            "n_vehicles_B": torch.zeros(nb, **i),
            "inv_v0_BV": torch.ones(nb, _V, **f),
            "wait_dt_BV": torch.zeros(nb, _V, **f),
            "xl_BN": torch.full((nb, N), dynamics.FAR, **f),
            "active_BN": torch.zeros(nb, N, **b),
            "from_top_BN": torch.ones(nb, N, **b),
            "stop_BN": torch.zeros(nb, N, **b),
            "desired_BN": torch.zeros(nb, N, **f),
            "sp_give_B1": torch.zeros(nb, 1, **f),
            "goal_pos_B1": torch.zeros(nb, 1, **f),
            "ego_tab_BAF": torch.zeros(nb, A, F, **f),
            "ego_lead_BA": torch.zeros(nb, A, **i),
            "prm_o_BFN": torch.zeros(nb, F, N, **f),
            "lead_o_BN": torch.ones(nb, N, **i),
            "legal_BA": torch.ones(nb, A, **b),
            # counters and flags
            "sim_steps_B": torch.zeros(nb, **i),
            "decisions_B": torch.zeros(nb, **i),
            "reward_B1": torch.zeros(nb, 1, **f),
            "collision_B1": torch.zeros(nb, 1, **b),
            "goal_B1": torch.zeros(nb, 1, **b),
            "terminated_B1": torch.zeros(nb, 1, **b),
            "truncated_B1": torch.zeros(nb, 1, **b),
            "done_B1": torch.zeros(nb, 1, **b),
        }
        for k, v in bufs.items():
            self.register_buffer(k, v)

    def _make_specs(self) -> None:
        bs, dev = self.batch_size, self.device
        self.observation_spec = Composite(
            observation=Bounded(low=-1.0, high=1.0, shape=(*bs, OBS_DIM), dtype=torch.float32, device=dev),
            action_mask=Binary(n=N_ACTIONS, shape=(*bs, N_ACTIONS), dtype=torch.bool, device=dev),
            collision=Binary(n=1, shape=(*bs, 1), dtype=torch.bool, device=dev),
            goal_reached=Binary(n=1, shape=(*bs, 1), dtype=torch.bool, device=dev),
            shape=bs,
            device=dev,
        )
        mask = torch.ones(*bs, N_ACTIONS + 1, dtype=torch.bool, device=dev)
        mask[..., FALLBACK_ACTION] = False
        self.action_spec = Categorical(N_ACTIONS + 1, shape=bs, dtype=torch.int64, device=dev, mask=mask)
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            shape=bs,
            device=dev,
        )

    # ------------------------------------------------------------------ seeding / checkpointing
    def _set_seed(self, seed) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        seeds = [seed] if isinstance(seed, int) else list(seed)
        if len(seeds) < 1 or self._nb % len(seeds):
            raise ValueError(f"seed: {len(seeds)} group seeds do not split the batch of {self._nb} rows evenly")
        self._generators = [torch.Generator(device=self.device) for _ in seeds]
        for g, s in zip(self._generators, seeds):
            g.manual_seed(int(s) % (2**63))

    @property
    def num_groups(self) -> int:
        """Number of row groups with their own generator (``len(seed)`` for a list of seeds, else 1)."""
        return len(self._generators)

    def get_rng_state(self) -> list:
        """States of the env's generators, one per row group (also part of ``state_dict()``)."""
        return [g.get_state() for g in self._generators]

    def set_rng_state(self, state: list) -> None:
        for g, st in zip(self._generators, state, strict=True):
            g.set_state(st)

    def get_extra_state(self) -> dict:
        return {"rng_state": self.get_rng_state(), "phase": self._phase}

    def set_extra_state(self, state: dict) -> None:
        self.set_rng_state(state["rng_state"])
        self._phase = int(state["phase"])
        self._sync_spec_mask()  # buffers are loaded before the extra state

    def _sync_spec_mask(self) -> None:
        spec_mask = self._buffers["legal_BA"].clone()
        spec_mask[:, FALLBACK_ACTION] = False
        self.action_spec.update_mask(spec_mask.reshape(*self.batch_size, N_ACTIONS + 1))

    # ------------------------------------------------------------------ public helpers
    @property
    def decision_index(self) -> torch.Tensor:
        """Decisions taken so far in each row's current episode, ``[*B]`` int64."""
        return self.decisions_B.reshape(self.batch_size)

    @property
    def sim_time(self) -> torch.Tensor:
        """Simulated time (s) of each row's current episode, ``[*B]``."""
        return (self.sim_steps_B.to(torch.float32) * self.config.sim_dt).reshape(self.batch_size)

    @property
    def action_mask_with_fallback(self) -> torch.Tensor:
        """``[*B, 7]`` bool: legal actions including the (always legal) fallback."""
        return self.legal_BA.reshape(*self.batch_size, N_ACTIONS + 1)

    def n_substeps(self) -> int:
        """Simulation steps the next decision will take (6 or 7 by default)."""
        return self._schedule[self._phase % len(self._schedule)]

    # ------------------------------------------------------------------ core
    def _observation(self) -> torch.Tensor:
        bf = self._buffers
        return self._obs_fn(
            bf["pos_BV"],
            bf["vel_BV"],
            bf["acc_BV"],
            bf["xl_BN"],
            bf["active_BN"],
            bf["goal_pos_B1"],
            self._half_extent,
            bf["_c_ego_scale"],
            bf["_c_slot_scale"],
        )

    def _outputs(self, obs: torch.Tensor, with_reward: bool) -> TensorDict:
        bf = self._buffers
        out = {
            "observation": obs,
            "action_mask": bf["legal_BA"][:, :N_ACTIONS].clone(),
            "collision": bf["collision_B1"],
            "goal_reached": bf["goal_B1"],
            "terminated": bf["terminated_B1"],
            "truncated": bf["truncated_B1"],
            "done": bf["done_B1"],
        }
        if with_reward:
            out["reward"] = bf["reward_B1"]
        if not self._flat:
            bs = self.batch_size
            out = {k: v.reshape(*bs, v.shape[-1]) for k, v in out.items()}
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: Optional[TensorDictBase] = None, **kwargs) -> TensorDictBase:
        nb = self._nb
        bf = self._buffers
        rm = None
        if tensordict is not None:
            r = tensordict.get("_reset", None)
            if r is not None:
                # a masked reset is partial even if it covers every row: it keeps the decision phase (the
                # 6/7-step schedule), so a row group of a population sees what its rows alone would
                rm = r.reshape(nb, -1).any(1)
        # each row group draws from its own generator, and only when one of its rows is reset (so a group
        # draws exactly what an env of its rows alone would)
        n = nb // len(self._generators)
        U = torch.zeros(nb, _N_UNIFORMS, device=self.device)
        for i, g in enumerate(self._generators):
            if rm is None or bool(rm[i * n : (i + 1) * n].any()):
                U[i * n : (i + 1) * n] = torch.rand(n, _N_UNIFORMS, generator=g, device=self.device)
        episode = self._sample_fn(
            U,
            bf["_c_scen_cum"],
            bf["_c_scen_code"],
            bf["_c_act_lo"],
            bf["_c_act_hi"],
            bf["_c_act_jl"],
            *self._sample_args,
        )
        new = dict(zip(self._EPISODE_KEYS, episode))
        for k in ("acc_BV", "wait_BV", "sim_steps_B", "decisions_B", "reward_B1", "collision_B1", "goal_B1",
                  "terminated_B1", "truncated_B1", "done_B1"):
            new[k] = torch.zeros_like(bf[k])
        if rm is None:
            self._phase = 0
            bf.update(new)
        else:
            for k, v in new.items():
                old = bf[k]
                bf[k] = torch.where(rm.reshape(nb, *([1] * (old.dim() - 1))), v, old)
        self._sync_spec_mask()
        return self._outputs(self._observation(), False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        nb = self._nb
        bf = self._buffers
        action = tensordict.get("action")
        if action.dtype.is_floating_point or action.dtype == torch.bool or action.numel() != nb:
            raise ValueError(
                f"action must be an integer tensor of shape {list(self.batch_size)} with values in "
                f"0..{FALLBACK_ACTION}, got dtype={action.dtype}, shape={list(action.shape)}"
            )
        a = action.reshape(nb)
        if a.dtype != torch.int64:
            a = a.to(torch.int64)
        n_sub = self._schedule[self._phase % len(self._schedule)]
        new, obs, viol = self._step_fn(
            bf["pos_BV"],
            bf["vel_BV"],
            bf["acc_BV"],
            bf["wait_BV"],
            a,
            bf["legal_BA"],
            bf["terminated_B1"],
            bf["truncated_B1"],
            bf["collision_B1"],
            bf["goal_B1"],
            bf["sim_steps_B"],
            bf["ego_tab_BAF"],
            bf["ego_lead_BA"],
            bf["prm_o_BFN"],
            bf["lead_o_BN"],
            bf["inv_v0_BV"],
            bf["wait_dt_BV"],
            bf["xl_BN"],
            bf["active_BN"],
            bf["goal_pos_B1"],
            bf["_c_col_m"],
            bf["_c_col_tb"],
            bf["_c_col_t"],
            bf["_c_col_wrap"],
            bf["_c_ego_scale"],
            bf["_c_slot_scale"],
            n_sub,
            *self._step_floats,
        )
        if self.config.check_actions and bool(viol.any()):
            raise ValueError(self._describe_violation(a, viol))
        self._phase += 1
        bf["decisions_B"] = bf["decisions_B"] + (~bf["done_B1"]).squeeze(1)
        bf.update(zip(self._STEP_KEYS, new))
        return self._outputs(obs, True)

    def _describe_violation(self, a: torch.Tensor, viol: torch.Tensor) -> str:
        rows = viol.nonzero().flatten().tolist()
        shape = list(self.batch_size)
        parts = []
        for r in rows[:8]:
            idx = list(torch.unravel_index(torch.tensor(r), self.batch_size)) if shape else []
            where = f"row {tuple(int(i) for i in idx)}" if shape else "the env"
            act = int(a[r])
            if act < 0 or act > FALLBACK_ACTION:
                parts.append(f"{where}: action {act} is out of range 0..{FALLBACK_ACTION}")
            else:
                legal = [k for k in range(N_ACTIONS + 1) if bool(self.legal_BA[r, k])]
                parts.append(
                    f"{where}: action {act} ({ACTION_NAMES[act]}) is masked: slot {act - 1} is empty "
                    f"(N={int(self.n_vehicles_B[r])}); legal actions are {legal}"
                )
        more = f" (and {len(rows) - 8} more rows)" if len(rows) > 8 else ""
        return "IntersectionEnv.step got illegal actions: " + "; ".join(parts) + more

    # ------------------------------------------------------------------ rendering
    def render(self, index: int = 0, text: Optional[str] = None, **kwargs):
        """RGB ``uint8`` array ``[H, W, 3]`` of env row ``index`` (flat index into the batch)."""
        from rpf_torchrl.envs.render import render_scene

        if not 0 <= index < self._nb:
            raise ValueError(f"index={index} is outside [0, {self._nb - 1}] (flat index into batch {list(self.batch_size)})")
        return render_scene(self, index, text=text, **kwargs)
