"""The intersection environment of Hoel, Tram, Sjöberg (ITSC 2020) as a batched TorchRL ``EnvBase``."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping, Optional, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.data.utils import ACTION_SPACE_MAP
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

from rpf_torchrl.layout import FALLBACK_ACTION, N_ACTIONS, OBS_DIM  # noqa: E402  (the layout, one place)
ACTION_NAMES = ("take way", "give way", "follow car 1", "follow car 2", "follow car 3", "follow car 4", "fallback")
#: names of the 27 observation entries, in order
OBS_FEATURES = ("p_goal_e", "v_e", "a_e") + tuple(
    f"{name}_{j}" for j in range(1, MAX_VEHICLES + 1) for name in ("ps_e", "pc_e", "ps_o", "pc_o", "v_o", "a_o")
)



class ActionSpec(Categorical):
    """``Categorical(7)`` of :class:`IntersectionEnv`; no mask is stored in it, and equality ignores one.

    The legal actions are state: they live in the tensordict's ``"action_mask"`` (and
    :meth:`IntersectionEnv.rand_action` samples from it). A transform such as TorchRL's
    ``ActionMask`` may still write a mask into a *copy* of this spec; comparing specs ignores that
    mask, so that ``TransformedEnv.rand_action`` keeps delegating to the env's mask-aware one.

    TorchRL looks an action space up by the spec's exact type (``torchrl.data.utils.ACTION_SPACE_MAP``,
    read by ``QValueActor``, ``QValueModule`` and ``DQNLoss``); this class is registered there as
    ``"categorical"``, so TorchRL's own DQN pieces take the env's spec as they take a ``Categorical``.

    >>> from torchrl.data.utils import ACTION_SPACE_MAP
    >>> ACTION_SPACE_MAP[ActionSpec]
    'categorical'
    """

    def __eq__(self, other):
        if not isinstance(other, Categorical):
            return False
        return (
            self.shape == other.shape
            and self.space == other.space
            and self.device == other.device
            and self.dtype == other.dtype
        )

    __hash__ = Categorical.__hash__


# TorchRL maps a spec to its action space by exact type: register the subclass as what it is
ACTION_SPACE_MAP.setdefault(ActionSpec, "categorical")


def _check_batch_size(batch_size) -> torch.Size:
    if batch_size is None:
        return torch.Size([])
    if isinstance(batch_size, (int, np.integer)) or not isinstance(batch_size, (Sequence, torch.Size)):
        raise TypeError(
            f"batch_size={batch_size!r} must be a sequence of ints such as [{batch_size}] or [] "
            f"(got {type(batch_size).__name__})"
        )
    if any(not isinstance(b, (int, np.integer)) or isinstance(b, bool) for b in batch_size):
        raise TypeError(f"batch_size={list(batch_size)!r} must contain ints")
    if any(b < 1 for b in batch_size):
        raise ValueError(f"batch_size={list(batch_size)} must have positive entries")
    return torch.Size([int(b) for b in batch_size])


def _check_seed(seed, batch_size: torch.Size):
    if seed is None or isinstance(seed, (int, np.integer)):
        return None if seed is None else int(seed)
    if isinstance(seed, bool) or not isinstance(seed, Sequence) or len(seed) == 0:
        raise TypeError(f"seed={seed!r} must be None, an int or a non-empty list of ints (one per seed group)")
    if any(isinstance(s, bool) or not isinstance(s, (int, np.integer)) for s in seed):
        raise TypeError(f"seed={list(seed)!r} must contain ints")
    S = len(seed)
    nb = int(math.prod(batch_size)) if len(batch_size) else 1
    if S > 1 and (len(batch_size) != 1 or nb % S != 0):
        raise ValueError(
            f"seed has {S} entries (seed groups) but batch_size={list(batch_size)}: a population env needs "
            f"a 1-D batch_size [S*n] divisible by S"
        )
    return [int(s) for s in seed]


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
        seed (int or list of int, optional): seed of the env's own ``torch.Generator``. A list
            ``[s_0, ..., s_{S-1}]`` makes a *population* env: ``batch_size=[S*n]`` is split into S
            contiguous groups of n rows, each with its own generator and decision phase, so that
            group g's episodes are bit-identical to ``IntersectionEnv(batch_size=[n], seed=s_g)``'s
            under the same per-row actions and reset masks (a group draws only at resets that reset
            one of its rows, as its own env would be reset only then). An int keeps a single generator.
        device (torch.device, optional): device of all tensors (default CPU).
        **overrides: fields of :class:`IntersectionConfig`, e.g. ``ood_speed=15.0``.

    Keys written by ``reset`` and ``step`` (``*B`` is the batch size):

    * ``"observation"`` ``[*B, 27]`` float32 in [-1, 1]: ``p^g_e/80, v_e/20, a_e/10`` then for slot
      j = 1..4 ``p^{s,j}_e/80, p^{c,j}_e/80, p^{s,j}_o/80, p^{c,j}_o/80, v^j_o/20, a^j_o/10``
      (scales in the config, values clamped); an empty slot is all −1. Slot j is the j-th
      generated vehicle; it keeps its slot for the whole episode (also after re-entering).
      ``p^s`` = front bumper → near edge of the other road's lane (the start of the intersection),
      ``p^c`` = centre → crossing point of the two lanes' centre lines.
    * ``"action_mask"`` ``[*B, 7]`` bool: legal actions, the same width and meaning as the action spec
      (follow car j is False when slot j is empty; column 6, the fallback a_safe, is always True).
      Learners with 6 outputs read its first 6 columns.
    * ``"collision"``, ``"goal_reached"`` ``[*B, 1]`` bool: the episode's outcome so far.
    * ``("next", "reward")`` ``[*B, 1]`` float32: +1 at the goal, −1 at a collision, minus
      ``(j/j_max)² Δτ/τ_max`` summed over the decision's non-terminating simulation steps.
    * ``"done"``, ``"terminated"``, ``"truncated"`` ``[*B, 1]`` bool: goal/collision terminate,
      the 20 s timeout truncates (``terminated=False``).

    Keys read: ``"action"`` ``[*B]`` int64 in 0..6 by ``step`` (0 take way, 1 give way,
    2..5 follow car 1..4, 6 = :data:`FALLBACK_ACTION` a_safe); ``"_reset"`` ``[*B, 1]`` bool by
    ``reset`` (partial reset). An out-of-range action or a masked one raises ``ValueError``;
    stepping before the first reset raises ``RuntimeError``, a tensordict without ``"action"``
    ``KeyError``, a non-bool ``"_reset"`` ``ValueError``.
    The action spec is :class:`ActionSpec` ``Categorical(7)`` without a mask: the tensordict's
    ``"action_mask"`` is the one truth, and :meth:`rand_action` samples from it (TorchRL's
    convention for state-dependent masks), so random rollouts of ``TransformedEnv`` copies,
    collectors with ``init_random_frames`` and ``check_env_specs`` take legal actions. Batched
    parents (``SerialEnv``/``ParallelEnv``) sample from their own spec: append TorchRL's
    ``ActionMask()`` transform to them for random actions (or use a mask-aware policy).

    Checkpointing: ``state_dict()`` holds all dynamic state as buffers plus the generator state
    and decision phase (``_extra_state``); ``load_state_dict`` resumes the identical trajectory.

    Examples:
        >>> env = IntersectionEnv(batch_size=[2], seed=0)
        >>> td = env.reset()
        >>> td["observation"].shape, td["action_mask"].shape
        (torch.Size([2, 27]), torch.Size([2, 7]))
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
        batch_size = _check_batch_size(batch_size)
        seeds = _check_seed(seed, batch_size)
        device = torch.device("cpu") if device is None else torch.device(device)
        super().__init__(device=device, batch_size=batch_size)
        self.config = cfg
        self._nb = int(math.prod(batch_size)) if len(batch_size) else 1
        # population seeding: S groups of n contiguous rows, each with its own generator and phase
        self._n_groups = 1 if seeds is None or isinstance(seeds, int) else len(seeds)
        self._group_rows = self._nb // self._n_groups
        self._generators = [torch.Generator(device=device) for _ in range(self._n_groups)]
        self._generator = self._generators[0]
        self._phases = [0] * self._n_groups
        self._started = False
        self._schedule = [int(s) for s in cfg.substep_schedule]
        self._make_constants()
        self._make_state()
        self._make_specs()
        self._flat = len(batch_size) == 1
        self._step_fn = _backend_fn("decision_step", cfg.backend)
        self._obs_fn = _backend_fn("build_observation", "eager" if cfg.backend == "eager" else "jit")
        self._sample_fn = _backend_fn("sample_episodes", "eager" if cfg.backend == "eager" else "jit")
        self._set_seed(seeds)

    @property
    def _phase(self) -> int:
        """Decision phase (index into the substep schedule) of group 0; all groups' are in ``_phases``."""
        return self._phases[0]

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
            # gap to a standing obstacle already passed: ignored (+inf), or ~0 for the ego under 'brake'
            "col_passed": torch.tensor(
                [1e-3 if c.give_way_past_stop == "brake" else inf] + [inf] * MAX_VEHICLES, **f32
            ),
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
        # scalar parts of dynamics.StepConstants / SampleParams (the tensor parts are the _c_* buffers)
        self._step_scalars = dict(
            max_steps=c.max_sim_steps,
            dt=c.sim_dt,
            ring=ring,
            s0=c.idm_min_gap,
            amax=c.idm_accel,
            k_dv=1.0 / (2.0 * math.sqrt(c.idm_accel * c.idm_decel)),
            delta=c.idm_delta,
            stop_duration=c.stop_duration,
            near_stop=c.idm_min_gap + 1.0,  # a stopping vehicle "stands at its line" within s0 + 1 m of it
            r_coll=0.5 * (c.vehicle_length + c.vehicle_width),  # boxes at right angles overlap iff both |d| < (L+W)/2
            pen_coef=(c.sim_dt / c.max_time) / (c.ego_max_jerk * c.sim_dt) ** 2,
            half_extent=self._half_extent,
        )
        self._sample_scalars = dict(
            n_min=c.n_vehicles_min,
            n_max=c.n_vehicles_max,
            lane_width=c.lane_width,
            length=c.vehicle_length,
            goal_distance=c.goal_distance,
            ego_d_min=c.ego_start_distance_min,
            ego_d_max=c.ego_start_distance_max,
            other_d_min=c.other_start_distance_min,
            other_d_max=c.other_start_distance_max,
            spawn_gap=c.min_spawn_gap,
            speed_min=c.other_speed_min,
            speed_max=c.other_speed_max,
            ood_speed=-1.0 if c.ood_speed is None else float(c.ood_speed),
            stop_probability=c.stop_probability,
            top_probability=c.top_probability,
            ego_speed=c.ego_start_speed,
            ego_v0=c.ego_desired_speed,
            ring=ring,
            other_max_decel=c.other_max_decel,
            amax=c.idm_accel,
            delta=c.idm_delta,
        )

    def _step_constants(self) -> dynamics.StepConstants:
        bf = self._buffers
        c = self.__dict__.get("_cached_step_constants")
        if c is None or c.col_m is not bf["_c_col_m"]:  # built once (again after .to())
            c = self.__dict__["_cached_step_constants"] = dynamics.StepConstants(
                bf["_c_col_m"], bf["_c_col_tb"], bf["_c_col_t"], bf["_c_col_wrap"], bf["_c_col_passed"],
                bf["_c_ego_scale"], bf["_c_slot_scale"], **self._step_scalars,
            )
        return c

    def _sample_params(self) -> dynamics.SampleParams:
        bf = self._buffers
        return dynamics.SampleParams(
            bf["_c_scen_cum"], bf["_c_scen_code"], bf["_c_act_lo"], bf["_c_act_hi"], bf["_c_act_jl"],
            **self._sample_scalars,
        )

    #: buffer names of the fields of dynamics.EpisodeParams, in order
    _EPISODE_KEYS = (
        "ego_tab_BAF", "ego_lead_BA", "prm_o_BFN", "lead_o_BN", "inv_v0_BV", "wait_dt_BV", "xl_BN",
        "active_BN", "goal_pos_B1", "legal_BA",
    )
    #: buffer names of the fields of dynamics.Scenario, in order
    _SCENARIO_KEYS = (
        "scenario_B", "n_vehicles_B", "pos_BV", "vel_BV", "from_top_BN", "stop_BN", "desired_BN", "sp_give_B1",
    )
    #: buffer names of the fields of dynamics.State, in order
    _STATE_KEYS = (
        "pos_BV", "vel_BV", "acc_BV", "wait_BV", "collision_B1", "goal_B1", "terminated_B1", "truncated_B1",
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
            action_mask=Binary(n=N_ACTIONS + 1, shape=(*bs, N_ACTIONS + 1), dtype=torch.bool, device=dev),
            collision=Binary(n=1, shape=(*bs, 1), dtype=torch.bool, device=dev),
            goal_reached=Binary(n=1, shape=(*bs, 1), dtype=torch.bool, device=dev),
            shape=bs,
            device=dev,
        )
        # no mask inside the spec: the tensordict's "action_mask" is the one truth (see rand_action)
        self.action_spec = ActionSpec(N_ACTIONS + 1, shape=bs, dtype=torch.int64, device=dev)
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=dev)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            terminated=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            truncated=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=dev),
            shape=bs,
            device=dev,
        )

    # ------------------------------------------------------------------ seeding / checkpointing
    def _set_seed(self, seed: Optional[int | Sequence[int]]) -> None:
        """Seed the generator(s): an int seeds group g with ``seed + g`` (one group: ``seed``), a list one seed per group."""
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        if isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + g for g in range(self._n_groups)]
        else:
            seeds = [int(s) for s in seed]
            if len(seeds) != self._n_groups:
                raise ValueError(f"seed={list(seed)} has {len(seeds)} entries; this env has {self._n_groups} seed groups")
        for gen, s in zip(self._generators, seeds):
            gen.manual_seed(s % (2**63))

    def get_rng_state(self) -> torch.Tensor:
        """State of the env's generator (one group; else the groups' states stacked ``[S, ...]``); also in ``state_dict()``."""
        if self._n_groups == 1:
            return self._generator.get_state()
        return torch.stack([g.get_state() for g in self._generators])

    def set_rng_state(self, state: torch.Tensor) -> None:
        states = [state] if self._n_groups == 1 else list(state.unbind(0))
        for gen, st in zip(self._generators, states):
            gen.set_state(st)

    def get_extra_state(self) -> dict:
        return {
            "rng_state": self._generator.get_state(),
            "rng_states": [g.get_state() for g in self._generators],
            "phase": self._phases[0],
            "phases": list(self._phases),
            "started": self._started,
        }

    def set_extra_state(self, state: dict) -> None:
        states = state.get("rng_states", [state["rng_state"]])
        phases = state.get("phases", [state["phase"]])
        if len(states) != self._n_groups:
            raise ValueError(
                f"the state holds {len(states)} seed group(s); this env has {self._n_groups}"
            )
        for gen, st in zip(self._generators, states):
            gen.set_state(st)
        self._phases = [int(p) for p in phases]
        self._started = bool(state.get("started", True))

    def rand_action(self, tensordict: Optional[TensorDictBase] = None) -> TensorDictBase:
        """A uniformly random *legal* action per row, drawn from ``tensordict["action_mask"]``.

        TorchRL's convention for envs with a state-dependent mask (as its ``TicTacToeEnv``): the mask
        is read from the tensordict (else the env's current mask), never from a spec updated in place,
        so ``TransformedEnv`` copies, collectors (``init_random_frames``) and ``check_env_specs`` all
        sample legal actions. The fallback (column 6, always legal) is among them. Uses the global
        torch RNG (like ``TensorSpec.rand``), not the env's generator(s).
        """
        mask = None if tensordict is None else tensordict.get("action_mask", None)
        if mask is None:
            mask = self.legal_BA
        if mask.shape[-1:] != (N_ACTIONS + 1,) or mask.numel() != self._nb * (N_ACTIONS + 1):
            raise ValueError(
                f"rand_action: 'action_mask' has shape {list(mask.shape)}, expected {[*self.batch_size, N_ACTIONS + 1]}"
            )
        m = mask.reshape(-1, N_ACTIONS + 1).to(torch.float32)
        a = torch.multinomial(m, 1).reshape(self.batch_size)
        if tensordict is None:
            return TensorDict({"action": a}, batch_size=self.batch_size, device=self.device)
        tensordict.set("action", a)
        return tensordict

    def _reset_proc_data(self, tensordict, tensordict_reset):
        # TorchRL merges a partial reset's output into the input tensordict and zero-pads the keys the
        # input lacks (a batched parent env passes only "_reset"): the rows not reset would get an
        # all-False action_mask and a zero observation. Our _reset output holds every row's current
        # data, so those keys are taken from it first.
        if tensordict is not None and "_reset" in tensordict.keys():
            missing = [k for k in self.observation_spec.keys() if k not in tensordict.keys()]
            if missing:
                tensordict.update(tensordict_reset.select(*missing))
        return super()._reset_proc_data(tensordict, tensordict_reset)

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

    @property
    def seed_groups(self) -> int:
        """Number S of seed groups (``seed=[s_0, ..., s_{S-1}]``; 1 for an int seed)."""
        return self._n_groups

    def n_substeps(self) -> int:
        """Simulation steps the next decision will take (6 or 7 by default; group 0's)."""
        return self._schedule[self._phases[0] % len(self._schedule)]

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
            "action_mask": bf["legal_BA"].clone(),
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
                if r.dtype != torch.bool:
                    raise ValueError(f"_reset must be a bool tensor, got dtype={r.dtype} (shape {list(r.shape)})")
                if r.numel() % nb != 0 or r.numel() == 0:
                    raise ValueError(f"_reset has shape {list(r.shape)}, expected {[*self.batch_size, 1]}")
                rm = r.reshape(nb, -1).any(1)
        if not self._started:
            rm = None
        if rm is not None and not bool(rm.any()):  # no row to reset: the current state, nothing drawn
            return self._outputs(self._observation(), False)
        if rm is None:
            rm_groups = [True] * self._n_groups
        else:
            rm_groups = [bool(x) for x in rm.reshape(self._n_groups, -1).all(1)]
        if all(rm_groups):
            rm = None
        n = self._group_rows
        if self._n_groups == 1:
            U = torch.rand(nb, _N_UNIFORMS, generator=self._generator, device=self.device)
        else:
            # a group draws only when one of its rows is reset: exactly what its own env would draw
            drawn = [True] * self._n_groups if rm is None else [bool(x) for x in rm.reshape(self._n_groups, -1).any(1)]
            U = torch.zeros(nb, _N_UNIFORMS, device=self.device)
            for g, (gen, draw) in enumerate(zip(self._generators, drawn)):
                if draw:
                    U[g * n : (g + 1) * n] = torch.rand(n, _N_UNIFORMS, generator=gen, device=self.device)
        episode, scenario = self._sample_fn(U, self._sample_params())
        new = dict(zip(self._EPISODE_KEYS, episode))
        new.update(zip(self._SCENARIO_KEYS, scenario))
        for k in ("acc_BV", "wait_BV", "sim_steps_B", "decisions_B", "reward_B1", "collision_B1", "goal_B1",
                  "terminated_B1", "truncated_B1", "done_B1"):
            new[k] = torch.zeros_like(bf[k])
        for g, full in enumerate(rm_groups):
            if full:  # a group reset whole starts its schedule again (as its own env would)
                self._phases[g] = 0
        self._started = True
        if rm is None:
            bf.update(new)
        else:
            for k, v in new.items():
                old = bf[k]
                bf[k] = torch.where(rm.reshape(nb, *([1] * (old.dim() - 1))), v, old)
        return self._outputs(self._observation(), False)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        nb = self._nb
        bf = self._buffers
        if not self._started:
            raise RuntimeError("IntersectionEnv.step called before reset(): call env.reset() first")
        action = tensordict.get("action", None)
        if action is None:
            raise KeyError(
                f"IntersectionEnv.step: the tensordict has no 'action' entry (keys: {sorted(map(str, tensordict.keys()))}); "
                f"set td['action'] to an int64 tensor of shape {list(self.batch_size)} in 0..{FALLBACK_ACTION}"
            )
        if action.dtype.is_floating_point or action.dtype == torch.bool or action.numel() != nb:
            raise ValueError(
                f"action must be an integer tensor of shape {list(self.batch_size)} with values in "
                f"0..{FALLBACK_ACTION}, got dtype={action.dtype}, shape={list(action.shape)}"
            )
        a = action.reshape(nb)
        if a.dtype != torch.int64:
            a = a.to(torch.int64)
        L = len(self._schedule)
        subs = [self._schedule[p % L] for p in self._phases]
        n_sub = max(subs)
        n_sub_B = None
        if min(subs) != n_sub:  # seed groups at different phases: per-row step counts
            n_sub_B = torch.tensor(subs, dtype=torch.int64, device=self.device).repeat_interleave(self._group_rows)
        res = self._step_fn(
            dynamics.State(*(bf[k] for k in self._STATE_KEYS)),
            a,
            dynamics.EpisodeParams(*(bf[k] for k in self._EPISODE_KEYS)),
            self._step_constants(),
            n_sub,
            n_sub_B,
        )
        res = dynamics.StepResult(dynamics.State(*res[0]), *res[1:])
        viol, obs = res.violation, res.observation
        if self.config.check_actions and bool(viol.any()):
            raise ValueError(self._describe_violation(a, viol))
        self._phases = [p + 1 for p in self._phases]
        bf["decisions_B"] = bf["decisions_B"] + (~bf["done_B1"]).squeeze(1)
        bf.update(zip(self._STATE_KEYS, res.state))
        bf["reward_B1"] = res.reward
        bf["done_B1"] = res.done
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
