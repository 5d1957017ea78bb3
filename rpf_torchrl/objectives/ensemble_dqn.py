"""Ensemble Double-DQN loss with randomized prior functions (Hoel, Tram, Sjöberg 2020, Eq. 4–5, III-G).

For a member-aligned batch (row ``k`` of ``[K, M]`` drawn from member ``k``'s bootstrap memory, see
:class:`rpf_torchrl.data.BootstrapReplayBuffer`), member ``k`` is trained on row ``k`` only:

.. math::

    a^*_{k,m} &= \\arg\\max_{a \\in \\mathcal{A}(s'_{k,m})} Q_k(s'_{k,m}, a; \\theta_k)
        \\qquad \\text{(online member, available actions only)} \\\\
    y_{k,m} &= r_{k,m} + \\gamma\\,(1 - \\text{terminated}_{k,m})\\, Q_k(s'_{k,m}, a^*_{k,m}; \\theta^-_k) \\\\
    L &= \\sum_{k=1}^{K} \\frac{1}{M} \\sum_{m=1}^{M} \\mathrm{Huber}_\\delta\\big(Q_k(s_{k,m}, a_{k,m}; \\theta_k) - y_{k,m}\\big)

where ``Q_k = f_{θ_k} + β p_{θ̂_k}`` (the frozen prior is part of the online *and* the target value,
Eq. 5), γ = 0.99, δ = 10 (Table II) and the target network ``θ⁻`` is a hard copy refreshed by
:class:`torchrl.objectives.HardUpdate`. Summing the per-member means gives each member exactly the
gradient of its own loss ``L(θ_k)`` (Eq. 5): the members share no weights, so Adam on the sum is ``K``
independent Adam updates (Adam is per-coordinate), done in one batched computation.

``target_action="ensemble"`` (an option, not the paper's) replaces the first line by the argmax of the
ensemble's mean online value, ``a^*_{k,m} = \\arg\\max_a \\frac{1}{K} \\sum_j Q_j(s'_{k,m}, a; \\theta_j)``,
still evaluated by member ``k``'s target network: every member backs up the action the ensemble
recommends at ``s'`` rather than its own best one (which, with one member acting per episode, is often
never played and so never corrected).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import HardUpdate
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import ValueEstimators
from torchrl.objectives.value import TD0Estimator

__all__ = ["EnsembleDQNLoss", "make_ensemble_dqn_loss", "make_loss_and_updater", "make_optimizer", "TARGET_ACTIONS"]

#: who picks the action at s' that member k's target network evaluates (Double DQN): member k's own
#: online network (the paper, III-G) or the ensemble's mean online value (an option)
TARGET_ACTIONS = ("member", "ensemble")


def _check_member_aligned_batch(tensordict: TensorDictBase) -> None:
    if tensordict.ndim != 2:
        raise ValueError(
            f"EnsembleDQNLoss expects a member-aligned batch [K, M], got batch_size {tuple(tensordict.batch_size)}"
        )


def _check_member_aligned_obs(net, *observations: torch.Tensor) -> None:
    K, O = net.total_members, net.obs_dim
    for x in observations:
        if x.ndim != 3 or x.shape[0] != K or x.shape[-1] != O:
            raise ValueError(
                f"member_aligned=True expects observation [K={K}, M, {O}] (row k for member k), "
                f"got shape {tuple(x.shape)}"
            )


class EnsembleDQNLoss(LossModule):
    """Member-aligned ensemble Double-DQN loss (Huber δ), in the style of :class:`torchrl.objectives.DQNLoss`.

    Args:
        value_network: either the :class:`rpf_torchrl.modules.EnsembleQNetwork` (the loss then wraps
            it with ``make_ensemble_value_module(net, member_aligned=True)``), or a member-aligned
            :class:`~tensordict.nn.TensorDictModule` reading the observation and writing
            ``action_value`` ``[K, M, A]`` (row ``k`` through member ``k`` only). Its parameters
            become ``loss.value_network_params``; a detached copy of parameters **and buffers** (so
            the frozen priors too) becomes ``loss.target_value_network_params``.

    Keyword Args:
        gamma (float): discount γ (Table II: 0.99), used by the TD(0) value estimator.
        delta (float): Huber threshold δ (Table II: 10), ``F.huber_loss(..., delta=delta)``.
        double_dqn (bool): Double DQN (paper III-G): the online member picks ``a*`` at ``s'``, the
            target member evaluates it. ``False``: max of the target member over available actions.
        delay_value (bool): keep a separate target network (refreshed by ``HardUpdate``). ``False``:
            the target is the (detached) online network. ``double_dqn`` requires ``delay_value``.
        use_action_mask (bool): restrict the argmax at ``s'`` to ``("next", action_mask)``
            (default True; the key must then be present). If a row has no available action the
            argmax runs over all actions (only expected at terminal ``s'``, which is not bootstrapped).
        target_action (str): who picks ``a*`` at ``s'`` for member ``k``'s target (Double DQN only):
            ``"member"`` (default, the paper: member ``k``'s online network) or ``"ensemble"`` (the
            argmax of the mean over the ensemble's members of their online ``Q`` at ``s'``; every member
            is run on every row's ``s'``, ``K×`` the rows of that forward pass).
        num_members (int, optional): members per ensemble for ``target_action="ensemble"``: the batch's
            ``K`` rows are consecutive groups of this many (a population of ``S`` stacked ensembles has
            ``S·num_members`` rows and each group averages only its own members). ``None``: one ensemble
            of all rows.

    Keys read (defaults; remap with :meth:`set_keys`), input batch ``[K, M]``:
        * the value network's in-keys (``observation`` ``[K, M, 27]``) and the same under ``"next"``;
        * ``action`` ``[K, M]`` (or ``[K, M, 1]``) int64 in ``[0, A)``;
        * ``("next", "action_mask")`` ``[K, M, A]`` bool;
        * ``("next", "reward")`` ``[K, M, 1]``; ``("next", "done")``, ``("next", "terminated")``
          ``[K, M, 1]`` bool (only ``terminated`` stops bootstrapping; ``truncated`` is ignored);
        * optional, ``prior_value`` and ``("next", "prior_value")`` ``[K, M, A]``: the frozen prior of
          member k at s and s' (stored at insertion; then no prior network runs in the update).
        * optional, with ``target_action="ensemble"``, ``("next", "ensemble_prior_value")`` ``[K, M, A]``:
          the mean over the row's ensemble of the members' priors at s' (e.g. the mean of the stored
          ``[K, A]`` priors); without it the priors are run on every row's s'.

    Keys written: none in the input. Output TensorDict (batch ``[]``):
        * ``loss`` ``[]`` — Σ_k mean_m Huber_δ; the only entry with a graph;
        * ``loss_per_member`` ``[K]``, ``td_error`` ``[]`` (mean ``|y − Q(s, a)|``), ``q_mean`` ``[]``
          (mean ``Q(s, a)``), ``target_mean`` ``[]`` (mean ``y``) — detached diagnostics.

    Optimiser: build it from ``loss.parameters()`` (e.g. :func:`make_optimizer`): those are the
    trainable weights ``θ`` only — priors are buffers and target weights are excluded by
    :class:`~torchrl.objectives.LossModule`.

    Examples:
        >>> from rpf_torchrl.modules import EnsembleQNetwork
        >>> K, M = 3, 4
        >>> loss_fn = EnsembleDQNLoss(EnsembleQNetwork(num_members=K), gamma=0.99, delta=10.0)
        >>> data = TensorDict({
        ...     "observation": torch.rand(K, M, 27) * 2 - 1,
        ...     "action": torch.randint(6, (K, M)),
        ...     ("next", "observation"): torch.rand(K, M, 27) * 2 - 1,
        ...     ("next", "action_mask"): torch.ones(K, M, 6, dtype=torch.bool),
        ...     ("next", "reward"): torch.zeros(K, M, 1),
        ...     ("next", "done"): torch.zeros(K, M, 1, dtype=torch.bool),
        ...     ("next", "terminated"): torch.zeros(K, M, 1, dtype=torch.bool),
        ... }, batch_size=[K, M])
        >>> out = loss_fn(data)
        >>> out["loss"].shape, out["loss_per_member"].shape, out["loss"].requires_grad
        (torch.Size([]), torch.Size([3]), True)
        >>> out["loss"].backward()
        >>> updater = HardUpdate(loss_fn, value_network_update_interval=20_000)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (``loss.set_keys(name=key)``).

        Attributes:
            advantage, value_target, value: forwarded to the TD(0) value estimator (unused otherwise).
            action_value: written by the value network, ``[K, M, A]``. Default ``"action_value"``.
            action: taken action, ``[K, M]`` int64. Default ``"action"``.
            action_mask: available actions, read under ``"next"``. Default ``"action_mask"``.
            reward, done, terminated: read under ``"next"``. Defaults ``"reward"``, ``"done"``,
                ``"terminated"``.
            prior_value: the frozen prior ``p(s; θ̂_k)`` of the row's member, ``[K, M, A]``, read at the
                root and under ``"next"`` if present (stored at insertion): the loss then runs no prior
                network. Default ``"prior_value"``.
            ensemble_prior_value: the ensemble's mean prior at ``s'``, ``[K, M, A]``, read under
                ``"next"`` if present with ``target_action="ensemble"``. Default ``"ensemble_prior_value"``.
        """

        advantage: NestedKey = "advantage"
        value_target: NestedKey = "value_target"
        value: NestedKey = "chosen_action_value"
        action_value: NestedKey = "action_value"
        action: NestedKey = "action"
        action_mask: NestedKey = "action_mask"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        prior_value: NestedKey = "prior_value"
        ensemble_prior_value: NestedKey = "ensemble_prior_value"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    out_keys = ["loss", "loss_per_member", "td_error", "q_mean", "target_mean"]

    value_network: TensorDictModule
    value_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        value_network: nn.Module,
        *,
        gamma: float = 0.99,
        delta: float = 10.0,
        double_dqn: bool = True,
        delay_value: bool = True,
        use_action_mask: bool = True,
        target_action: str = "member",
        num_members: int | None = None,
    ) -> None:
        if not isinstance(value_network, TensorDictModule):
            from rpf_torchrl.modules.ensemble import EnsembleQNetwork, make_ensemble_value_module

            if not isinstance(value_network, EnsembleQNetwork):
                raise TypeError(
                    "value_network must be an EnsembleQNetwork or a member-aligned TensorDictModule, "
                    f"got {type(value_network).__name__}"
                )
            value_network = make_ensemble_value_module(value_network, member_aligned=True)
        gamma, delta = float(gamma), float(delta)
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma!r}")
        if not delta > 0.0:
            raise ValueError(f"delta must be > 0, got {delta!r}")
        if double_dqn and not delay_value:
            raise ValueError("double_dqn=True requires delay_value=True")
        if target_action not in TARGET_ACTIONS:
            raise ValueError(f"target_action must be one of {TARGET_ACTIONS}, got {target_action!r}")
        if target_action == "ensemble" and not double_dqn:
            raise ValueError("target_action='ensemble' picks the Double DQN action at s': it needs double_dqn=True")
        if num_members is not None and (isinstance(num_members, bool) or not isinstance(num_members, int)
                                        or num_members < 1):
            raise ValueError(f"num_members must be None or an int >= 1, got {num_members!r}")
        super().__init__()
        self.target_action = target_action
        self.num_members = num_members
        self.double_dqn = bool(double_dqn)
        self.delay_value = bool(delay_value)
        self.use_action_mask = bool(use_action_mask)
        self.delta = delta
        self.gamma = gamma
        self._in_keys = None
        self.convert_to_functional(value_network, "value_network", create_target_params=self.delay_value)
        self.value_network_in_keys = list(value_network.in_keys)
        # Built eagerly (DQNLoss builds it lazily), so that state_dict() has the same keys on a fresh loss.
        self.make_value_estimator(ValueEstimators.TD0, gamma=gamma)

    # ------------------------------------------------------------------ keys
    def _forward_value_estimator_keys(self, **kwargs) -> None:
        if self._value_estimator is not None:
            self._value_estimator.set_keys(
                advantage=self.tensor_keys.advantage,
                value_target=self.tensor_keys.value_target,
                value=self.tensor_keys.value,
                reward=self.tensor_keys.reward,
                done=self.tensor_keys.done,
                terminated=self.tensor_keys.terminated,
            )
        self._set_in_keys()

    def _set_in_keys(self) -> None:
        keys = [
            self.tensor_keys.action,
            ("next", self.tensor_keys.reward),
            ("next", self.tensor_keys.done),
            ("next", self.tensor_keys.terminated),
            *self.value_network.in_keys,
            *[("next", key) for key in self.value_network.in_keys],
        ]
        if self.use_action_mask:
            keys.append(("next", self.tensor_keys.action_mask))
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self):
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    # -------------------------------------------------------- value estimator
    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """Build the target's value estimator: TD(0) (one-step, as in the paper) with ``gamma``.

        ``hyperparams`` override the defaults (``gamma=self.gamma``). Only ``ValueEstimators.TD0``
        (or a ready :class:`~torchrl.objectives.value.ValueEstimatorBase` instance/subclass) is supported.
        """
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            self._forward_value_estimator_keys()
            return self
        if value_type != ValueEstimators.TD0:
            raise NotImplementedError(f"EnsembleDQNLoss supports only ValueEstimators.TD0, got {value_type}")
        hp.pop("value_network", None)
        self._value_estimator = TD0Estimator(**hp, value_network=None)
        if "gamma" in hyperparams:
            self.gamma = float(hyperparams["gamma"])
        self._forward_value_estimator_keys()
        return self

    # ------------------------------------------------------------------ loss
    def _target_q(self, td: TensorDictBase) -> torch.Tensor:
        if not self.delay_value:
            return self.value_network(td).get(self.tensor_keys.action_value)
        with self.target_value_network_params.to_module(self.value_network, preserve_module_state=False):
            out = self.value_network(td)
        return out.get(self.tensor_keys.action_value)

    def _next_action_mask(self, next_td: TensorDictBase) -> torch.Tensor | None:
        """``("next", action_mask)`` if masking is on (a clear error when the batch has none), else None."""
        if not self.use_action_mask:
            return None
        mask = next_td.get(self.tensor_keys.action_mask, None)
        if mask is None:
            raise KeyError(
                f"EnsembleDQNLoss(use_action_mask=True) needs ('next', {self.tensor_keys.action_mask!r}) in the "
                f"batch; it has {sorted(map(str, next_td.keys()))} under 'next' (pass use_action_mask=False for an "
                "env without action masks, or remap the key with loss.set_keys(action_mask=...))"
            )
        return mask

    @staticmethod
    def _masked_argmax(q: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        if mask is None:
            return q.argmax(-1, keepdim=True)
        mask = mask[..., : q.shape[-1]]  # the learned actions' columns (an env mask may add the fallback)
        # a row without any available action falls back to all actions (terminal s' only)
        mask = mask | ~mask.any(-1, keepdim=True)
        return torch.where(mask, q, torch.finfo(q.dtype).min).argmax(-1, keepdim=True)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Loss of a member-aligned ``[K, M]`` batch; see the class docstring for keys and outputs.

        Cost, when the value network is an :class:`~rpf_torchrl.modules.EnsembleQNetwork` (wrapped by
        :func:`~rpf_torchrl.modules.make_ensemble_value_module` in member-aligned mode, as this loss
        builds it): four batched trunk passes from weights read directly from ``value_network_params`` and
        ``target_value_network_params`` (no module call, no parameter swap):

        * with gradient: the online ``f`` at ``s`` (``[K, M]``; the backward pass covers only these rows);
        * without: the online ``f`` at ``s'`` (Double DQN's argmax), the target ``f`` at ``s'`` and the
          prior at ``[s', s]`` (``[K, 2M]``) — unless the batch carries ``prior_value`` at ``s`` and
          ``s'`` (stored at insertion), which are then used instead and no prior network runs.
          With ``target_action="ensemble"`` the online ``f`` at ``s'`` runs on ``[K, K·M]`` instead (every
          member on its ensemble's rows) and the prior there too unless ``("next", "ensemble_prior_value")``
          is in the batch (``scripts/bench.py update``: 1.46× the update's time at K = 10, M = 32).

        The frozen prior is computed once per state and shared by the online and the target value at
        ``s'``: it is the same network in both (buffers, never trained; ``HardUpdate`` copies identical
        values), so this is the same computation as running the whole target network, with fewer ops.

        Any other member-aligned value module takes the generic path: the online network on ``s`` and
        ``s'`` in one call (``[K, 2M]``, the ``s'`` half detached), the target network (parameters swapped
        in from ``target_value_network_params``) on ``s'`` under ``torch.no_grad()``.
        """
        _check_member_aligned_batch(tensordict)
        fast = self._fast_weights()
        try:
            if fast is not None:
                q_sa_KM, target_KM = self._fast_q_and_target(tensordict, *fast)
            else:
                q_sa_KM, target_KM = self._generic_q_and_target(tensordict)
        except (AttributeError, RuntimeError, IndexError, NotImplementedError, TypeError):
            self._check_batch(tensordict)  # names the key, dtype or shape at fault, if it is the batch
            raise
        elementwise = F.huber_loss(q_sa_KM, target_KM, reduction="none", delta=self.delta)
        loss_per_member = elementwise.mean(-1)
        loss = loss_per_member.sum()
        with torch.no_grad():
            td_error = (target_KM - q_sa_KM).abs().mean()
            q_mean = q_sa_KM.mean()
        return TensorDict(
            loss=loss,
            loss_per_member=loss_per_member.detach(),
            td_error=td_error,
            q_mean=q_mean,
            target_mean=target_KM.mean(),
        )

    def _check_batch(self, tensordict: TensorDictBase) -> None:
        """Raise the one-line error naming what is wrong with a member-aligned batch (a missing key, a wrong
        dtype, shape or action); called only after the loss failed, so it costs nothing otherwise."""
        K, M = tensordict.batch_size
        keys = self.tensor_keys
        need = [keys.action, *self.value_network_in_keys, *[("next", k) for k in self.value_network_in_keys],
                ("next", keys.reward), ("next", keys.done), ("next", keys.terminated)]
        if self.use_action_mask:
            need.append(("next", keys.action_mask))
        missing = [k for k in need if tensordict.get(k, None) is None]
        if missing:
            hint = " (use_action_mask=False for an env without masks)" if ("next", keys.action_mask) in missing else ""
            raise KeyError(
                f"EnsembleDQNLoss: the batch has no {missing} (keys: {sorted(map(str, tensordict.keys(True, True)))}); "
                f"store them in the replay buffer, or remap the keys with loss.set_keys(...){hint}"
            )
        dtype = next(iter(self.value_network_params.values(True, True))).dtype
        for key in self.value_network_in_keys:
            for k in (key, ("next", key)):
                obs = tensordict.get(k)
                if obs.dtype != dtype:
                    raise TypeError(f"EnsembleDQNLoss: {k!r} is {obs.dtype} but the network's weights are {dtype}: "
                                    f"store it as {dtype}")
        action = tensordict.get(keys.action)
        if action.dtype.is_floating_point or action.dtype == torch.bool or tuple(action.shape) not in ((K, M), (K, M, 1)):
            raise ValueError(
                f"EnsembleDQNLoss: {keys.action!r} must be integer action indices [K, M] = {[K, M]}, got {action.dtype} "
                f"{list(action.shape)} (a one-hot action: store its argmax)"
            )
        for key in (keys.reward, keys.done, keys.terminated):
            value = tensordict.get(("next", key))
            if tuple(value.shape) != (K, M, 1):
                raise ValueError(
                    f"EnsembleDQNLoss: ('next', {key!r}) must have shape [K, M, 1] = {[K, M, 1]}, got {list(value.shape)}"
                )
        n_actions = getattr(getattr(getattr(self.value_network, "module", None), "net", None), "n_actions", None)
        if n_actions is not None and bool(((action < 0) | (action >= n_actions)).any()):
            raise ValueError(f"EnsembleDQNLoss: {keys.action!r} must be in [0, {n_actions - 1}] (the network's "
                             f"{n_actions} actions), got values in [{int(action.min())}, {int(action.max())}]")
        if self.use_action_mask:
            mask = tensordict.get(("next", keys.action_mask))
            if mask.dtype != torch.bool or mask.shape[:-1] != (K, M) or (n_actions is not None and mask.shape[-1] < n_actions):
                raise ValueError(
                    f"EnsembleDQNLoss: ('next', {keys.action_mask!r}) must be a bool mask [K, M, A] (A = the network's "
                    f"actions, or wider), got {mask.dtype} {list(mask.shape)}"
                )

    def _gather_action(self, tensordict: TensorDictBase, q_KMA: torch.Tensor) -> torch.Tensor:
        action = tensordict.get(self.tensor_keys.action)
        if action.ndim == q_KMA.ndim:
            action = action.squeeze(-1)
        return q_KMA.gather(-1, action.unsqueeze(-1)).squeeze(-1)

    def _td0_target(
        self, tensordict: TensorDictBase, q_next_online, q_next_target: torch.Tensor, mask
    ) -> torch.Tensor:
        a_star = self._masked_argmax(q_next_online if self.double_dqn else q_next_target, mask)
        next_value = q_next_target.gather(-1, a_star)  # [K, M, 1]
        # y = r + γ (1 − terminated) Q⁻(s', a*), by TorchRL's TD(0) estimator
        return self.value_estimator.value_estimate(tensordict, next_value=next_value).squeeze(-1)

    def _generic_q_and_target(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        keys = self.tensor_keys
        K, M = tensordict.batch_size
        next_td = tensordict.get("next")
        in_keys = self.value_network_in_keys
        q_next_online = None
        if self.target_action == "ensemble":
            q_KMA = self._online(tensordict.select(*in_keys)).get(keys.action_value)
            with torch.no_grad():
                rows = TensorDict({k: self._all_members_rows(next_td.get(k)) for k in in_keys},
                                  batch_size=[K, self._group(K)[1] * M])
                q_next_online = self._ensemble_mean(self._online(rows).get(keys.action_value))
        elif self.double_dqn:
            both = TensorDict(
                {k: torch.cat([tensordict.get(k), next_td.get(k)], dim=1) for k in in_keys},
                batch_size=[K, 2 * M],
            )
            q_both = self._online(both).get(keys.action_value)
            q_KMA, q_next_online = q_both[:, :M], q_both[:, M:].detach()
        else:
            q_KMA = self._online(tensordict.select(*in_keys)).get(keys.action_value)
        q_sa_KM = self._gather_action(tensordict, q_KMA)
        with torch.no_grad():
            mask = self._next_action_mask(next_td)
            q_next_target = self._target_q(next_td.select(*in_keys))
            target_KM = self._td0_target(tensordict, q_next_online, q_next_target, mask)
        return q_sa_KM, target_KM

    def _fast_q_and_target(
        self, tensordict: TensorDictBase, net, online_f, target_f, prior
    ) -> tuple[torch.Tensor, torch.Tensor]:
        obs_key = self.value_network_in_keys[0]
        next_td = tensordict.get("next")
        obs_KMO, next_obs_KMO = tensordict.get(obs_key), next_td.get(obs_key)
        _check_member_aligned_obs(net, obs_KMO, next_obs_KMO)
        beta, trunk = net.prior_scale, net.f.functional
        ensemble = self.target_action == "ensemble"
        with torch.no_grad():
            # Separate [K, M] passes measured faster than one pass over stacked weight sets.
            f_next_online = trunk(online_f, next_obs_KMO) if self.double_dqn and not ensemble else None
            # without a target network, the (detached) online f is the target's f
            if self.delay_value:
                f_next_target = trunk(target_f, next_obs_KMO)
            else:
                f_next_target = f_next_online if self.double_dqn else trunk(online_f, next_obs_KMO)
            if prior is not None:
                p_KMA = tensordict.get(self.tensor_keys.prior_value, None)
                p_next = next_td.get(self.tensor_keys.prior_value, None)
                if p_KMA is None or p_next is None:
                    # the prior once for [s', s]; p(s') serves the online and the target value alike
                    p_next, p_KMA = trunk(prior, torch.cat([next_obs_KMO, obs_KMO], dim=1)).chunk(2, dim=1)
                q_next_target = f_next_target + beta * p_next
                q_next_online = f_next_online + beta * p_next if f_next_online is not None else None
            else:
                q_next_target, q_next_online = f_next_target, f_next_online
            if ensemble:  # every member on every row's s' of its ensemble, averaged over the members
                rows = self._all_members_rows(next_obs_KMO)
                q_next_online = self._ensemble_mean(trunk(online_f, rows))
                if prior is not None:
                    p_mean = next_td.get(self.tensor_keys.ensemble_prior_value, None)
                    if p_mean is None:
                        p_mean = self._ensemble_mean(trunk(prior, rows))
                    q_next_online = q_next_online + beta * p_mean
        q_KMA = net.f.functional(online_f, obs_KMO)
        if prior is not None:
            q_KMA = q_KMA + beta * p_KMA
        q_sa_KM = self._gather_action(tensordict, q_KMA)
        with torch.no_grad():
            mask = self._next_action_mask(next_td)
            target_KM = self._td0_target(tensordict, q_next_online, q_next_target, mask)
        return q_sa_KM, target_KM

    def _group(self, rows: int) -> tuple[int, int]:
        """``(S, K)``: the batch's ``rows`` member rows as ``S`` ensembles of ``K`` (``num_members``)."""
        K = self.num_members or rows
        if rows % K:
            raise ValueError(f"EnsembleDQNLoss(num_members={K}): the batch's {rows} member rows are not whole "
                             f"ensembles of {K}")
        return rows // K, K

    def _all_members_rows(self, x: torch.Tensor) -> torch.Tensor:
        """``[S K, M, *F]`` → ``[S K, K M, *F]``: row ``j`` holds every row of ``j``'s ensemble (member-aligned,
        so member ``j`` runs on all of them)."""
        S, K = self._group(x.shape[0])
        tail = x.shape[2:]
        return x.reshape(S, 1, K * x.shape[1], *tail).expand(S, K, K * x.shape[1], *tail).reshape(S * K, -1, *tail)

    def _ensemble_mean(self, q_all: torch.Tensor) -> torch.Tensor:
        """``[S K, K M, A]`` (member ``j`` on its ensemble's rows) → ``[S K, M, A]``: row ``(k, m)``'s mean over
        the members ``j`` of its ensemble."""
        S, K = self._group(q_all.shape[0])
        return q_all.view(S, K, K, -1, q_all.shape[-1]).mean(1).reshape(S * K, -1, q_all.shape[-1])

    def _fast_weights(self):
        """``(net, online f, target f, prior)`` weight lists for the direct path, or ``None``.

        The direct path applies when the value network is ``make_ensemble_value_module(net,
        member_aligned=True)`` with no hooks. The tensors are those of ``value_network_params`` /
        ``target_value_network_params`` (updated in place by the optimiser and ``HardUpdate``); the
        list is cached, and the cache is erased by ``.to()``/``.apply`` (LossModule) and by
        :meth:`load_state_dict`.
        """
        cached = self.__dict__.get("_cache_fast_weights")
        if cached is None:
            cached = self.__dict__["_cache_fast_weights"] = self._build_fast_weights()
        if not cached:
            return None
        from rpf_torchrl.modules.ensemble import _have_forward_hooks

        if _have_forward_hooks(cached[0]):
            return None
        return cached[1:]

    def _build_fast_weights(self) -> tuple:
        from rpf_torchrl.modules.ensemble import EnsembleQNetwork, EnsembleQNetworkMode

        vn = self.value_network
        mode = getattr(vn, "module", None)
        if not (
            type(vn) is TensorDictModule
            and type(mode) is EnsembleQNetworkMode
            and mode.member_aligned
            and type(mode.net) is EnsembleQNetwork
            and len(vn.in_keys) == 1
            and vn.out_keys == [self.tensor_keys.action_value]
        ):
            return ()
        net = mode.net
        names = net.trunk_weight_names()

        def get(params, name):
            return params.get(("module", "net", *name.split(".")))

        try:
            online = [get(self.value_network_params, n) for n in names]
            target = [get(self.target_value_network_params, n) for n in names] if self.delay_value else None
            prior = None
            if net.prior is not None:
                prior = [get(self.value_network_params, "prior." + n[len("f."):]) for n in names]
        except KeyError:
            return ()
        return (list(vn.modules()), net, online, target, prior)

    def load_state_dict(self, *args, **kwargs):
        out = super().load_state_dict(*args, **kwargs)
        self._erase_cache()
        return out

    def _online(self, td: TensorDictBase) -> TensorDictBase:
        if self._online_params_are_module_params():
            return self.value_network(td)
        with self.value_network_params.to_module(self.value_network, preserve_module_state=False):
            return self.value_network(td)

    def _online_params_are_module_params(self) -> bool:
        # True when value_network_params' parameters are the module's own tensors (the normal case:
        # convert_to_functional keeps them); cached, the cache is erased by .to()/.apply (LossModule).
        cached = self.__dict__.get("_cache_online_is_module")
        if cached is None:
            own = {id(p) for p in self.value_network.parameters()}
            params = [v for v in self.value_network_params.values(True, True) if isinstance(v, nn.Parameter)]
            cached = bool(params) and all(id(p) in own for p in params)
            self.__dict__["_cache_online_is_module"] = cached
        return cached


def make_ensemble_dqn_loss(
    net: nn.Module,
    *,
    gamma: float = 0.99,
    delta: float = 10.0,
    double_dqn: bool = True,
    delay_value: bool = True,
    use_action_mask: bool = True,
    target_action: str = "member",
    num_members: int | None = None,
) -> EnsembleDQNLoss:
    """Factory with the paper's defaults (Table II); see :class:`EnsembleDQNLoss`."""
    return EnsembleDQNLoss(
        net,
        gamma=gamma,
        delta=delta,
        double_dqn=double_dqn,
        delay_value=delay_value,
        use_action_mask=use_action_mask,
        target_action=target_action,
        num_members=num_members,
    )


#: a tensor goes to fused Adam when every agent's block of it holds a multiple of this many elements
FUSED_BLOCK = 64


def make_optimizer(loss: LossModule, *, lr: float = 5e-4, population_size: int | None = None,
                   fused: bool = True) -> torch.optim.Adam:
    """Adam (Table II: η = 5e-4) over ``loss.parameters()`` — trainable weights only, never priors/targets.

    PyTorch's fused CPU kernel (``fused=True``, ~4× the single-tensor one here) on every tensor whose
    per-agent block (``numel / population_size``; a population stacks S agents along dim 0) is a multiple
    of :data:`FUSED_BLOCK` elements; the single-tensor kernel (``foreach=False, fused=False``) on the rest
    (small biases), in a second parameter group. The reason is a population's bit-identity: the fused
    kernel runs a vectorised body and a scalar tail that round differently, so a coordinate's result
    depends on where it falls in its tensor. Where every agent's block is a whole number of vectors, an
    agent's coordinates fall in the same path inside a population as alone (measured here, AVX-512: blocks
    of 4–7, 28–31, 36–39 or 43–47 elements differed, multiples of 16 never; 64 covers AVX2's 8 too), so
    an agent trained inside a population still gets bit for bit the weights it gets alone
    (``tests/test_population.py``). ``population_size``: S (default: the loss's
    :class:`~rpf_torchrl.modules.EnsembleQNetwork`'s, else 1). The groups differ only in the kernel.
    ``fused=False``: the single-tensor kernel on every tensor, one group (what training used before round 3's
    speed work; its numbers differ from the fused kernel's in the last bits).
    """
    params = list(loss.parameters())
    if not fused:
        return torch.optim.Adam([{"params": params, "fused": False, "foreach": False}], lr=lr)
    if population_size is None:
        net = getattr(getattr(getattr(loss, "value_network", None), "module", None), "net", None)
        population_size = getattr(net, "population_size", 1)
    fused = [p for p in params if (p.numel() // population_size) % FUSED_BLOCK == 0]
    single = [p for p in params if (p.numel() // population_size) % FUSED_BLOCK != 0]
    groups = [{"params": g, "fused": f, "foreach": False} for g, f in ((fused, True), (single, False)) if g]
    return torch.optim.Adam(groups, lr=lr)


def make_loss_and_updater(
    net: nn.Module,
    *,
    gamma: float = 0.99,
    delta: float = 10.0,
    double_dqn: bool = True,
    target_update_interval: int = 20_000,
    lr: float = 5e-4,
    use_action_mask: bool = True,
    fused_adam: bool = True,
    target_action: str = "member",
    num_members: int | None = None,
) -> tuple[EnsembleDQNLoss, HardUpdate, torch.optim.Adam]:
    """Loss, target updater and optimiser with the paper's defaults (Table II).

    Call ``updater.step()`` once per gradient update. Note TorchRL's ``HardUpdate`` copies on the
    call where its counter equals ``value_network_update_interval`` and then resets it, i.e. every
    ``interval + 1`` calls; this factory passes ``target_update_interval - 1`` so the copy happens
    every ``target_update_interval`` updates exactly.
    """
    interval = target_update_interval
    if isinstance(interval, bool) or not isinstance(interval, int) or interval < 1:
        raise ValueError(f"target_update_interval must be an int >= 1, got {target_update_interval!r}")
    loss = make_ensemble_dqn_loss(
        net,
        gamma=gamma,
        delta=delta,
        double_dqn=double_dqn,
        use_action_mask=use_action_mask,
        target_action=target_action,
        num_members=num_members,
    )
    updater = HardUpdate(loss, value_network_update_interval=target_update_interval - 1)
    return loss, updater, make_optimizer(loss, lr=lr, fused=fused_adam)


def update_step(buffer, loss: LossModule, optim: torch.optim.Optimizer, updater: HardUpdate) -> TensorDictBase:
    """One gradient update of every member (Algorithm 1's inner loop, batched over K): sample a
    member-aligned batch from ``buffer`` (an object with ``sample()``, or a ready batch), compute
    ``loss``, backward, ``optim.step()``, ``updater.step()``. Returns the loss TensorDict."""
    if not isinstance(buffer, TensorDictBase) and not callable(getattr(buffer, "sample", None)):
        raise TypeError(f"update_step: buffer must be a replay buffer (with sample()) or a sampled batch, "
                        f"got {type(buffer).__name__}")
    batch = buffer if isinstance(buffer, TensorDictBase) else buffer.sample()
    optim.zero_grad(set_to_none=True)
    loss_td = loss(batch)
    loss_td["loss"].backward()
    optim.step()
    updater.step()
    return loss_td
