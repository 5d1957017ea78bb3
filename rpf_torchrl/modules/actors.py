"""Action selection on top of :class:`~rpf_torchrl.modules.EnsembleQNetwork`.

* :class:`ThompsonQValueModule` / :func:`make_thompson_actor` — training policy of the ensemble RPF
  agent (paper Alg. 1): greedy w.r.t. member ν, ν drawn once per episode (``SampleEnsembleMember``).
* :class:`ConfidenceGatedQValueModule` / :func:`make_gated_actor` — evaluation policy (paper Eq. 6,
  Sect. II-C): argmax of the ensemble-mean Q among actions with ``c_v < cv_safe``, else ``a_safe``.
* :func:`make_dqn_actor` — DQN baseline: mean-greedy (K=1) followed by TorchRL's ε-greedy
  :class:`~torchrl.modules.EGreedyModule` with mask-aware random actions.

Every module masks unavailable actions (``action_mask`` False) with ``-inf``: they are never chosen.

Action encoding: with ``action_spec=None`` an actor writes integer indices ``[*B]`` int64, the
intersection's encoding; the ``make_*_actor`` factories then refuse a network that is not the
intersection's (``obs_dim=27, n_actions=6``), since a one-hot env (TorchRL ``GymEnv``'s default) would
read every index as action 0. For any other env pass ``action_spec=env.action_spec`` (``Categorical``,
``OneHot`` or a ``Composite`` holding the action): actions are then written in the spec's encoding, and
the network's action count and the fallback are checked against the spec when the actor is built.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import Tensor
from torchrl.data import Categorical, Composite, OneHot
from torchrl.modules import EGreedyModule

from rpf_torchrl.modules.ensemble import EnsembleQNetwork, make_ensemble_value_module

__all__ = [
    "FALLBACK_ACTION",
    "ThompsonQValueModule",
    "ConfidenceGatedQValueModule",
    "make_thompson_actor",
    "make_gated_actor",
    "make_dqn_actor",
    "EnsembleActor",
    "GroupedRNG",
    "LearnedActionEGreedyModule",
]

from rpf_torchrl.layout import FALLBACK_ACTION, N_ACTIONS, OBS_DIM  # noqa: E402  (the intersection's layout, one place)


class _KeyedModule(TensorDictModuleBase):
    """Key bookkeeping shared by the action-selection modules (TorchRL-style ``set_keys``)."""

    _in_key_names: tuple[str, ...] = ()
    _out_key_names: tuple[str, ...] = ()

    def _init_keys(self, **keys) -> None:
        for name, key in keys.items():
            setattr(self, name, key)
        self._update_in_out_keys()

    def _update_in_out_keys(self) -> None:
        self.in_keys = [getattr(self, n) for n in self._in_key_names if getattr(self, n) is not None]
        self.out_keys = [getattr(self, n) for n in self._out_key_names if getattr(self, n) is not None]

    def set_keys(self, **kwargs):
        """Remap keys, e.g. ``module.set_keys(action_mask_key="mask")``; returns ``self``."""
        valid = set(self._in_key_names) | set(self._out_key_names)
        for name, key in kwargs.items():
            if name not in valid:
                raise ValueError(
                    f"{type(self).__name__}.set_keys: unknown key name {name!r}; valid: {sorted(valid)}"
                )
            setattr(self, name, key)
        self._update_in_out_keys()
        return self

    def _init_spec(self, action_spec, action_key="action") -> None:
        """The env's action spec (optional): ``Categorical(n)`` (integer actions) or ``OneHot(n)`` (one-hot
        actions, as TorchRL's default ``GymEnv``), or a ``Composite`` holding one at ``action_key`` (e.g.
        ``env.full_action_spec``); the module then checks its actions against ``n`` and writes them in the
        spec's encoding."""
        self.spec = _leaf_action_spec(type(self).__name__, action_spec, action_key)

    def _get_action_value(self, tensordict: TensorDictBase) -> Tensor:
        q = tensordict.get(self.action_value_key, None)
        name = type(self).__name__
        if q is None:
            raise KeyError(
                f"{name}: no {self.action_value_key!r} in the input (keys: {sorted(map(str, tensordict.keys()))}); "
                "it is written by the ensemble value module in front of it (use the make_*_actor factories), "
                "or remap the key with set_keys(action_value_key=...)"
            )
        if q.dim() < max(2, tensordict.batch_dims + 2) or not q.dtype.is_floating_point:
            raise ValueError(
                f"{name}: {self.action_value_key!r} must be a float tensor [*B, K, A] (K ensemble members, A actions), "
                f"got {q.dtype} of shape {list(q.shape)}; an EnsembleQNetwork in acting mode writes it"
            )
        return q

    def _write_action(self, tensordict: TensorDictBase, action_B: Tensor, n_learned: int) -> None:
        if self.spec is not None:
            n = int(self.spec.space.n)
            if n_learned > n:
                raise ValueError(
                    f"{type(self).__name__}: the network has {n_learned} actions but the action spec only {n}: "
                    f"build the EnsembleQNetwork with n_actions={n} (or pass the env's own action_spec)"
                )
            if isinstance(self.spec, OneHot):
                action_B = torch.nn.functional.one_hot(action_B, n).to(self.spec.dtype)
        tensordict.set(self.action_key, action_B)

    def _mask_BA(self, tensordict: TensorDictBase, q_BA: Tensor) -> Tensor:
        if self.action_mask_key is None:
            return torch.ones(q_BA.shape, dtype=torch.bool, device=q_BA.device)
        mask_BA = tensordict.get(self.action_mask_key, None)
        if mask_BA is None:
            raise KeyError(
                f"{type(self).__name__}: no {self.action_mask_key!r} in the input (keys: "
                f"{sorted(map(str, tensordict.keys()))}); build the actor with action_mask_key=None for an env "
                "without action masks (every action is then available), or remap the key with set_keys"
            )
        A = q_BA.shape[-1]
        if mask_BA.shape[-1] > A:
            # an env's mask may carry more columns than the learned actions (the intersection's
            # 7th, the fallback): the first A columns are the learned actions' mask
            mask_BA = mask_BA[..., :A]
        if mask_BA.shape != q_BA.shape:
            raise ValueError(
                f"{type(self).__name__}: {self.action_mask_key!r} has shape {list(mask_BA.shape)}, expected "
                f"{list(q_BA.shape)} ([*B, A] with A={A} the network's actions, or wider with extra columns after "
                "them); build the network with the env's action count, or pass action_mask_key=None"
            )
        if mask_BA.dtype != torch.bool:
            if mask_BA.dtype.is_complex or not bool(((mask_BA == 0) | (mask_BA == 1)).all()):
                raise ValueError(
                    f"{type(self).__name__}: {self.action_mask_key!r} must be a bool mask (True = available), got "
                    f"{mask_BA.dtype} values other than 0/1; pass the env's boolean action mask"
                )
            mask_BA = mask_BA.to(torch.bool)
        return mask_BA


class EnsembleActor(TensorDictSequential):
    """The :class:`~tensordict.nn.TensorDictSequential` built by the ``make_*_actor`` factories: the same
    modules, keys and results, plus :meth:`set_keys` over the action modules. (A hand-written fast path
    of its call measured 0.995× end to end, `bench.py train`-style, and was removed.)
    """

    def set_keys(self, **kwargs) -> "EnsembleActor":
        """Remap keys of the action-selection modules (``actor.set_keys(action_mask_key="mask")``, the
        names of their ``set_keys``) and recompute the actor's ``in_keys`` / ``out_keys``; returns ``self``.
        A name no module knows raises ``ValueError``."""
        keyed = [m for m in self.module if isinstance(m, _KeyedModule)]
        known = {n for m in keyed for n in (*m._in_key_names, *m._out_key_names)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise ValueError(f"EnsembleActor.set_keys: unknown key name(s) {unknown}; valid: {sorted(known)}")
        for m in keyed:
            mine = {k: v for k, v in kwargs.items() if k in (*m._in_key_names, *m._out_key_names)}
            if mine:
                m.set_keys(**mine)
        in_keys, out_keys = [], []
        for m in self.module:  # an input is a key read before any module wrote it
            in_keys += [k for k in m.in_keys if k not in out_keys and k not in in_keys]
            out_keys += [k for k in m.out_keys if k not in out_keys]
        self.in_keys, self.out_keys = in_keys, out_keys
        return self


def _masked_argmax(values_BA: Tensor, allowed_BA: Tensor) -> Tensor:
    """argmax over the last dim among ``allowed`` entries (first index on ties)."""
    return values_BA.masked_fill(~allowed_BA, -math.inf).argmax(dim=-1)


def _leaf_action_spec(who: str, action_spec, action_key="action"):
    """``action_spec`` as a ``Categorical`` / ``OneHot`` leaf (a ``Composite``'s entry at ``action_key``), or None."""
    if isinstance(action_spec, Composite):
        try:
            action_spec = action_spec[action_key]
        except KeyError:
            raise KeyError(
                f"{who}: the Composite action_spec has no {action_key!r} entry (keys: "
                f"{sorted(map(str, action_spec.keys(True, True)))}); pass the action's own spec, e.g. env.action_spec"
            ) from None
    if action_spec is not None and not isinstance(action_spec, (Categorical, OneHot)):
        raise TypeError(
            f"{who}: action_spec must be a torchrl Categorical or OneHot spec (e.g. env.action_spec), "
            f"got {type(action_spec).__name__}"
        )
    return action_spec


def _check_actor_args(who: str, net, action_spec, action_key, fallback_action=None):
    """Build-time checks of a ``make_*_actor`` factory: the network, the action encoding, its action count and
    the fallback, each against the env's ``action_spec`` (or, without one, the intersection's layout)."""
    if not isinstance(net, EnsembleQNetwork):
        raise TypeError(f"{who}: net must be an rpf_torchrl.modules.EnsembleQNetwork, got {type(net).__name__}")
    spec = _leaf_action_spec(who, action_spec, action_key)
    if spec is None:
        if (net.obs_dim, net.n_actions) != (OBS_DIM, N_ACTIONS):
            raise ValueError(
                f"{who}: pass action_spec=env.action_spec for this network (obs_dim={net.obs_dim}, "
                f"n_actions={net.n_actions}): without it the actor writes integer indices, the intersection's "
                "encoding, and a one-hot env (TorchRL GymEnv's default) would read every one as action 0"
            )
        if fallback_action is not None and fallback_action > N_ACTIONS:
            raise ValueError(
                f"{who}: fallback_action={fallback_action} is not an action of the intersection (0..{N_ACTIONS}); "
                "pass the env's own fallback_action and action_spec=env.action_spec"
            )
        return
    n = int(spec.space.n)
    if net.n_actions > n:
        raise ValueError(
            f"{who}: the network has n_actions={net.n_actions} but action_spec has {n} actions: build the "
            f"EnsembleQNetwork with n_actions={n} (or fewer, the env's learned actions)"
        )


class ThompsonQValueModule(_KeyedModule):
    """Greedy action of the episode's ensemble member ν among available actions.

    Reads:
        * ``action_value_key`` ``[*B, K, A]`` float (``"action_value"``),
        * ``ensemble_index_key`` ``[*B]`` int64 in ``{0..K−1}`` (``"ensemble_index"``),
        * ``action_mask_key`` ``[*B, A]`` bool (``"action_mask"``; ``None`` = all available).

    Writes:
        * ``action_key`` ``[*B]`` int64 (``"action"``) = ``argmax_{a available} Q_ν(s, a)``.

    All constructor args are keyword-only: the key names (remap later with :meth:`set_keys`) and the
    env's ``action_spec`` (optional; with a ``OneHot`` spec the action is written one-hot).

    A missing ``ensemble_index`` raises ``KeyError`` naming :class:`~rpf_torchrl.envs.SampleEnsembleMember`,
    the transform that writes it; an index outside ``[0, K)`` or of a non-integer dtype ``ValueError``.

    >>> from tensordict import TensorDict
    >>> q_BKA = torch.tensor([[[0., 1., 2.], [5., 1., 0.]]])          # B=1, K=2, A=3
    >>> td = TensorDict(action_value=q_BKA, ensemble_index=torch.tensor([1]),
    ...                 action_mask=torch.tensor([[False, True, True]]), batch_size=[1])
    >>> ThompsonQValueModule()(td)["action"]
    tensor([1])
    """

    _in_key_names = ("action_value_key", "ensemble_index_key", "action_mask_key")
    _out_key_names = ("action_key",)

    def __init__(
        self,
        *,
        action_value_key="action_value",
        ensemble_index_key="ensemble_index",
        action_mask_key="action_mask",
        action_key="action",
        action_spec=None,
    ) -> None:
        super().__init__()
        self._init_spec(action_spec, action_key)
        self._init_keys(
            action_value_key=action_value_key,
            ensemble_index_key=ensemble_index_key,
            action_mask_key=action_mask_key,
            action_key=action_key,
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q_BKA = self._get_action_value(tensordict)
        idx_B = tensordict.get(self.ensemble_index_key, None)
        if idx_B is None:
            raise KeyError(
                f"ThompsonQValueModule: no {self.ensemble_index_key!r} in the input (keys: "
                f"{sorted(map(str, tensordict.keys()))}); it is written by the env transform "
                f"rpf_torchrl.envs.SampleEnsembleMember: use TransformedEnv(env, SampleEnsembleMember(num_members="
                f"{q_BKA.shape[-2]})), or remap the key with set_keys(ensemble_index_key=...)"
            )
        if idx_B.dtype.is_floating_point or idx_B.dtype.is_complex or idx_B.dtype == torch.bool:
            raise ValueError(
                f"ThompsonQValueModule: {self.ensemble_index_key!r} must be an integer tensor (member indices), "
                f"got {idx_B.dtype}"
            )
        idx_B = idx_B.to(torch.int64)
        K, A = q_BKA.shape[-2:]
        if idx_B.shape != q_BKA.shape[:-2]:
            raise ValueError(
                f"ThompsonQValueModule: {self.ensemble_index_key!r} has shape {list(idx_B.shape)}, expected "
                f"{list(q_BKA.shape[:-2])} (one member index per row of {self.action_value_key!r} "
                f"{list(q_BKA.shape)})"
            )
        if idx_B.numel() and (idx_B.min() < 0 or idx_B.max() >= K):
            raise ValueError(
                f"ThompsonQValueModule: {self.ensemble_index_key!r} must be in [0, {K - 1}] (the network has K={K} "
                f"members), got values in [{int(idx_B.min())}, {int(idx_B.max())}]: set SampleEnsembleMember's "
                f"num_members={K}"
            )
        gather_B1A = idx_B[..., None, None].expand(*idx_B.shape, 1, A)
        q_BA = q_BKA.gather(-2, gather_B1A).squeeze(-2)
        action_B = _masked_argmax(q_BA, self._mask_BA(tensordict, q_BA))
        self._write_action(tensordict, action_B, A)
        return tensordict


class ConfidenceGatedQValueModule(_KeyedModule):
    """Mean-greedy action subject to the confidence criterion ``c_v < cv_safe`` (paper Eq. 6).

    Per action ``a``: ``mean = (1/K) Σ_k Q_k(s, a)``, ``std`` the *population* std over members
    (ddof=0, i.e. ``sqrt((1/K) Σ_k (Q_k − mean)²)``), and ``c_v = std / max(|mean|, eps)``, clamped to
    the dtype's largest finite value: no NaN, no inf, no division by zero; a (near-)zero mean with
    nonzero std gives a huge c_v (uncertain), K = 1 gives std = 0 hence c_v = 0.

    The chosen action is ``argmax mean`` over actions that are available (``action_mask``) *and* have
    ``c_v < cv_safe`` (strict, as in Eq. 6). If no available action qualifies, ``action =
    fallback_action`` (a_safe) and ``fallback_used = True``. ``cv_safe = inf`` is the plain masked
    mean-greedy policy (never falls back while some action is available).

    Reads:
        * ``action_value_key`` ``[*B, K, A]`` float (``"action_value"``),
        * ``action_mask_key`` ``[*B, A]`` bool (``"action_mask"``; ``None`` = all available).

    Writes:
        * ``action_key`` ``[*B]`` int64 (``"action"``), in ``{0..A−1} ∪ {fallback_action}``,
        * ``cv_key`` ``[*B, A]`` float (``"cv"``),
        * ``fallback_used_key`` ``[*B]`` bool (``"fallback_used"``),
        * ``action_cv_key`` ``[*B]`` float (``"action_cv"``): c_v of the *recommended* action, i.e. the
          mean-greedy available action before gating (the paper's "c_v of the chosen action", Fig. 6);
          meaningless (c_v of action 0) in a row with no available action at all.

    Args (keyword-only): ``cv_safe`` (> 0, paper: 0.2), ``fallback_action`` (6, the intersection's a_safe;
    pass another env's own), ``eps`` (> 0), the key names above (``None`` for
    ``cv_key``/``action_cv_key``/``fallback_used_key`` skips writing it) and the env's ``action_spec``
    (optional, ``Categorical``, ``OneHot`` or a ``Composite`` holding the action): ``fallback_action`` is
    checked against it here, and with a ``OneHot`` spec the action is written one-hot. Without a spec the
    action is the integer index (the module alone checks nothing more; :func:`make_gated_actor` does).

    A missing ``action_value`` / ``action_mask`` raises ``KeyError`` naming the key and the fix; a mask of
    the wrong width, or not 0/1, ``ValueError``.

    >>> from tensordict import TensorDict
    >>> q_BKA = torch.tensor([[[1.0, 2.0], [1.2, 4.0]],   # cv = [0.0909, 0.3333]: action 1 rejected
    ...                       [[1.0, 2.5], [3.0, 2.5]]])  # cv = [0.5, 0.0]
    >>> td = TensorDict(action_value=q_BKA, action_mask=torch.ones(2, 2, dtype=torch.bool), batch_size=[2])
    >>> out = ConfidenceGatedQValueModule(cv_safe=0.2)(td)
    >>> out["action"], out["fallback_used"], out["action_cv"]
    (tensor([0, 1]), tensor([False, False]), tensor([0.3333, 0.0000]))
    >>> out["cv"]
    tensor([[0.0909, 0.3333],
            [0.5000, 0.0000]])
    >>> out = ConfidenceGatedQValueModule(cv_safe=0.05)(td)  # row 0: nothing confident enough -> a_safe
    >>> out["action"], out["fallback_used"]
    (tensor([6, 1]), tensor([ True, False]))
    """

    _in_key_names = ("action_value_key", "action_mask_key")
    _out_key_names = ("action_key", "cv_key", "fallback_used_key", "action_cv_key")

    def __init__(
        self,
        *,
        cv_safe: float = 0.2,
        fallback_action: int = FALLBACK_ACTION,
        eps: float = 1e-8,
        action_value_key="action_value",
        action_mask_key="action_mask",
        action_key="action",
        cv_key="cv",
        fallback_used_key="fallback_used",
        action_cv_key="action_cv",
        action_spec=None,
    ) -> None:
        super().__init__()
        cv_safe = float(cv_safe)
        if not cv_safe > 0.0:  # also rejects NaN
            raise ValueError(f"cv_safe must be > 0 (float('inf') disables the gate), got {cv_safe!r}")
        eps = float(eps)
        if not (eps > 0.0 and math.isfinite(eps)):
            raise ValueError(f"eps must be a finite float > 0, got {eps!r}")
        if isinstance(fallback_action, bool) or not isinstance(fallback_action, int) or fallback_action < 0:
            raise ValueError(f"fallback_action must be an int >= 0, got {fallback_action!r}")
        self._init_spec(action_spec, action_key)
        if self.spec is not None and fallback_action >= int(self.spec.space.n):
            n = int(self.spec.space.n)
            raise ValueError(f"fallback_action={fallback_action} is not an action of the action spec "
                             f"(0..{n - 1}): pass the env's fallback action explicitly, fallback_action=<0..{n - 1}>")
        self.cv_safe = cv_safe
        self.fallback_action = fallback_action
        self.eps = eps
        self._init_keys(
            action_value_key=action_value_key,
            action_mask_key=action_mask_key,
            action_key=action_key,
            cv_key=cv_key,
            fallback_used_key=fallback_used_key,
            action_cv_key=action_cv_key,
        )

    def coefficient_of_variation(self, q_BKA: Tensor) -> tuple[Tensor, Tensor]:
        """``(mean_BA, cv_BA)`` over the member dim ``-2`` (population std, guarded denominator)."""
        mean_BA = q_BKA.mean(dim=-2)
        std_BA = q_BKA.std(dim=-2, correction=0)
        cv_BA = std_BA / mean_BA.abs().clamp_min(self.eps)
        return mean_BA, cv_BA.clamp(max=torch.finfo(cv_BA.dtype).max)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        q_BKA = self._get_action_value(tensordict)
        mean_BA, cv_BA = self.coefficient_of_variation(q_BKA)
        available_BA = self._mask_BA(tensordict, mean_BA)
        confident_BA = available_BA & (cv_BA < self.cv_safe)
        gated_B = _masked_argmax(mean_BA, confident_BA)
        fallback_B = ~confident_BA.any(dim=-1)
        action_B = torch.where(fallback_B, torch.full_like(gated_B, self.fallback_action), gated_B)
        self._write_action(tensordict, action_B, mean_BA.shape[-1])
        if self.cv_key is not None:
            tensordict.set(self.cv_key, cv_BA)
        if self.fallback_used_key is not None:
            tensordict.set(self.fallback_used_key, fallback_B)
        if self.action_cv_key is not None:
            recommended_B = _masked_argmax(mean_BA, available_BA)
            tensordict.set(self.action_cv_key, cv_BA.gather(-1, recommended_B.unsqueeze(-1)).squeeze(-1))
        return tensordict

    def extra_repr(self) -> str:
        return f"cv_safe={self.cv_safe}, fallback_action={self.fallback_action}, eps={self.eps}"


class GroupedRNG(TensorDictModuleBase):
    """Runs a random ``module`` (e.g. TorchRL's :class:`~torchrl.modules.EGreedyModule`) on S contiguous
    row groups of a batch, each group with its own torch RNG stream (population training: every agent
    explores with its own seed, as it would alone).

    Group ``g`` sees the global torch RNG in state ``seeds[g]``'s stream, continued from its previous
    call; the caller's global RNG is left untouched. Reads and writes ``module``'s keys; the states are
    saved in ``state_dict()`` (extra state).

    >>> from tensordict import TensorDict
    >>> from torchrl.modules import EGreedyModule
    >>> eg = EGreedyModule(spec=Categorical(4), eps_init=1.0, eps_end=1.0)
    >>> td = TensorDict(action=torch.zeros(6, dtype=torch.int64), batch_size=[6])
    >>> both = GroupedRNG(eg, seeds=[0, 1])(td.clone())["action"]
    >>> torch.equal(both[3:], GroupedRNG(eg, seeds=[1])(td[:3].clone())["action"])
    True
    """

    def __init__(self, module, *, seeds: list[int]) -> None:
        super().__init__()
        seeds = list(seeds)
        if not seeds or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds):
            raise ValueError(f"seeds must be a non-empty list of ints, got {seeds!r}")
        self.module = module
        self.in_keys = list(module.in_keys)
        self.out_keys = list(module.out_keys)
        self._states = [torch.Generator().manual_seed(s).get_state() for s in seeds]

    @property
    def num_groups(self) -> int:
        return len(self._states)

    def get_extra_state(self) -> dict:
        return {"rng_states": [s.clone() for s in self._states]}

    def set_extra_state(self, state: dict) -> None:
        if len(state["rng_states"]) != len(self._states):
            raise ValueError(f"{len(state['rng_states'])} RNG states for {len(self._states)} groups")
        self._states = [s.clone() for s in state["rng_states"]]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        S, N = len(self._states), tensordict.shape[0]
        if N % S:
            raise ValueError(f"{S} row groups need a batch divisible by {S}, got {N} rows")
        n = N // S
        outs = []
        with torch.random.fork_rng(devices=[]):
            for g in range(S):
                torch.set_rng_state(self._states[g])
                outs.append(self.module(tensordict[g * n : (g + 1) * n]))
                self._states[g] = torch.get_rng_state()
        for key in self.out_keys:
            tensordict.set(key, torch.cat([o.get(key) for o in outs]))
        return tensordict


def make_thompson_actor(
    net: EnsembleQNetwork,
    *,
    observation_key="observation",
    action_value_key="action_value",
    ensemble_index_key="ensemble_index",
    action_mask_key="action_mask",
    action_key="action",
    action_spec=None,
) -> EnsembleActor:
    """Training actor of the ensemble RPF agent: ``EnsembleActor(value module, Thompson)``.

    Reads ``observation [*B, O]``, ``ensemble_index [*B]``, ``action_mask [*B, A]`` (or wider: the
    intersection's is ``[*B, 7]``, its first ``A = 6`` columns are read; ``action_mask_key=None`` for an env
    without a mask); writes ``action_value [*B, K, A]`` and ``action`` (``[*B]`` int64, or one-hot
    ``[*B, n]`` with a ``OneHot`` ``action_spec``). The env must carry ``ensemble_index``: append
    :class:`~rpf_torchrl.envs.SampleEnsembleMember` ``(num_members=K)`` to it. For an env other than the
    intersection pass ``action_spec=env.action_spec`` (see the module docstring); the network's action
    count is checked against it here.

    >>> from tensordict import TensorDict
    >>> actor = make_thompson_actor(EnsembleQNetwork(num_members=3))
    >>> td = TensorDict(observation=torch.zeros(4, 27), ensemble_index=torch.tensor([0, 1, 2, 0]),
    ...                 action_mask=torch.ones(4, 6, dtype=torch.bool), batch_size=[4])
    >>> actor(td)["action"].shape
    torch.Size([4])
    """
    _check_actor_args("make_thompson_actor", net, action_spec, action_key)
    return EnsembleActor(
        make_ensemble_value_module(
            net, member_aligned=False, observation_key=observation_key, action_value_key=action_value_key
        ),
        ThompsonQValueModule(
            action_value_key=action_value_key,
            ensemble_index_key=ensemble_index_key,
            action_mask_key=action_mask_key,
            action_key=action_key,
            action_spec=action_spec,
        ),
    )


def make_gated_actor(
    net: EnsembleQNetwork,
    *,
    cv_safe: float = 0.2,
    fallback_action: int = FALLBACK_ACTION,
    eps: float = 1e-8,
    observation_key="observation",
    action_value_key="action_value",
    action_mask_key="action_mask",
    action_key="action",
    action_spec=None,
) -> EnsembleActor:
    """Evaluation actor (paper Eq. 6): ``EnsembleActor(value module, ConfidenceGatedQValueModule)``.

    Reads ``observation``, ``action_mask``; writes ``action_value``, ``action``, ``cv``,
    ``fallback_used``, ``action_cv`` (shapes as in :class:`ConfidenceGatedQValueModule`).
    ``cv_safe=float("inf")`` gives the ungated mean-greedy policy (also the DQN's greedy test policy).
    For an env other than the intersection pass ``action_spec=env.action_spec`` and that env's own
    ``fallback_action`` (default 6, the intersection's a_safe): both and the network's action count are
    checked against the spec here, when the actor is built, not when the gate first fires.

    >>> from tensordict import TensorDict
    >>> actor = make_gated_actor(EnsembleQNetwork(num_members=3), cv_safe=float("inf"))
    >>> td = actor(TensorDict(observation=torch.zeros(2, 27), action_mask=torch.ones(2, 6, dtype=torch.bool),
    ...                       batch_size=[2]))
    >>> td["action"].shape, td["cv"].shape, td["fallback_used"].any().item()
    (torch.Size([2]), torch.Size([2, 6]), False)
    """
    _check_actor_args("make_gated_actor", net, action_spec, action_key, fallback_action)
    return EnsembleActor(
        make_ensemble_value_module(
            net, member_aligned=False, observation_key=observation_key, action_value_key=action_value_key
        ),
        ConfidenceGatedQValueModule(
            cv_safe=cv_safe,
            fallback_action=fallback_action,
            eps=eps,
            action_value_key=action_value_key,
            action_mask_key=action_mask_key,
            action_key=action_key,
            action_spec=action_spec,
        ),
    )


class LearnedActionEGreedyModule(EGreedyModule):
    """TorchRL's :class:`~torchrl.modules.EGreedyModule` whose mask is the first ``spec.n`` columns of ``action_mask``.

    The env's ``action_mask`` may be wider than the learned actions (the intersection's is
    ``[*B, 7]``, column 6 the fallback a_safe): random actions stay among the ``n`` learned ones
    (never the fallback). Same draws as ``EGreedyModule`` for a mask of width ``n``.
    """

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        key = self.action_mask_key
        mask = None if key is None else tensordict.get(key, None)
        spec = self.spec
        if isinstance(spec, Composite):
            spec = spec[self.action_key]
        n = int(spec.space.n)
        if mask is None or mask.shape[-1] == n:
            return super().forward(tensordict)
        view = tensordict.empty()
        view.set(self.action_key, tensordict.get(self.action_key))
        view.set(key, mask[..., :n])
        tensordict.set(self.action_key, super().forward(view).get(self.action_key))
        return tensordict


def make_dqn_actor(
    net: EnsembleQNetwork,
    *,
    eps_init: float = 1.0,
    eps_end: float = 0.05,
    annealing_num_steps: int = 1_000_000,
    observation_key="observation",
    action_value_key="action_value",
    action_mask_key="action_mask",
    action_key="action",
    seeds: list[int] | None = None,
    action_spec=None,
    fallback_action: int = FALLBACK_ACTION,
) -> EnsembleActor:
    """DQN-baseline training actor: mean-greedy (``cv_safe=inf``) then TorchRL's ε-greedy.

    ``EnsembleActor(value module, ConfidenceGatedQValueModule(cv_safe=inf), EGreedyModule)``.
    The :class:`~torchrl.modules.EGreedyModule` is ``actor[-1]``: call ``actor[-1].step(n)`` after
    ``n`` env steps to anneal ε linearly from ``eps_init`` to ``eps_end`` over ``annealing_num_steps``
    (paper Table II: 1 → 0.05 over 1e6). Random actions are drawn uniformly among the *available*
    learned actions (spec ``Categorical(net.n_actions)`` with ``action_mask``); they never include the
    fallback. Randomness uses the global torch RNG (seed with ``torch.manual_seed``), or, with
    ``seeds`` (one per row group of a population, see :class:`GroupedRNG`), a private stream per group;
    the :class:`~torchrl.modules.EGreedyModule` is then ``actor[-1].module``. Under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)`` the ε step is skipped (greedy test policy).
    ε is a buffer, so it is in ``actor.state_dict()``. Another env: pass its ``action_spec``
    (``Categorical`` or ``OneHot``: with ``OneHot`` greedy and random actions are one-hot; required for a
    network that is not the intersection's) and its ``fallback_action`` (checked against the spec when
    the actor is built; taken only in a row with no available action), and ``action_mask_key=None`` if it
    has no mask (every action available).

    Reads ``observation``, ``action_mask``; writes ``action_value``, ``action``, ``cv``,
    ``fallback_used``, ``action_cv``.

    >>> from tensordict import TensorDict
    >>> actor = make_dqn_actor(EnsembleQNetwork(num_members=1, prior_scale=0.0), annealing_num_steps=10)
    >>> actor[-1].step(10); round(actor[-1].eps.item(), 4)
    0.05
    >>> mask = torch.zeros(5, 6, dtype=torch.bool); mask[:, 3] = True
    >>> actor(TensorDict(observation=torch.zeros(5, 27), action_mask=mask, batch_size=[5]))["action"]
    tensor([3, 3, 3, 3, 3])
    """
    _check_actor_args("make_dqn_actor", net, action_spec, action_key, fallback_action)
    for name, value in (("eps_init", eps_init), ("eps_end", eps_end)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"make_dqn_actor: {name} must be a float in [0, 1], got {value!r}")
    if isinstance(annealing_num_steps, bool) or not isinstance(annealing_num_steps, int) or annealing_num_steps < 1:
        raise ValueError(f"make_dqn_actor: annealing_num_steps must be an int >= 1, got {annealing_num_steps!r}")
    action_spec = _leaf_action_spec("make_dqn_actor", action_spec, action_key)
    gate = ConfidenceGatedQValueModule(
        cv_safe=math.inf,
        action_value_key=action_value_key,
        action_mask_key=action_mask_key,
        action_key=action_key,
        action_spec=action_spec,
        fallback_action=fallback_action,
    )
    one_hot = isinstance(action_spec, OneHot)
    egreedy = LearnedActionEGreedyModule(
        spec=OneHot(net.n_actions, dtype=action_spec.dtype) if one_hot else Categorical(net.n_actions, dtype=torch.int64),
        eps_init=float(eps_init),
        eps_end=float(eps_end),
        annealing_num_steps=annealing_num_steps,
        action_key=action_key,
        action_mask_key=action_mask_key,
    )
    if seeds is not None:
        egreedy = GroupedRNG(egreedy, seeds=seeds)
    return EnsembleActor(
        make_ensemble_value_module(
            net, member_aligned=False, observation_key=observation_key, action_value_key=action_value_key
        ),
        gate,
        egreedy,
    )
