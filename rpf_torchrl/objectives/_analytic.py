"""Analytic gradients of the ensemble Double-DQN loss, in one TorchScript function.

:meth:`rpf_torchrl.objectives.EnsembleDQNLoss.loss_and_grad` uses :func:`loss_and_grads` instead of
``loss(td)["loss"].backward()`` when the value network is the standard
:class:`~rpf_torchrl.modules.EnsembleQNetwork`. It computes the same loss (Eq. 5: Double DQN over the
available actions, TD(0) target, Huber δ, per-member mean summed over members) and the gradient of every
trainable weight by the chain rule written out for this network (baddbmm layers, ReLU, concatenation,
dueling head), without building an autograd graph. The arithmetic is the same as autograd's (the tests
compare both); what is saved is the per-op overhead of Python, the dispatcher and the autograd engine,
which dominates at these tiny sizes: one update is a few hundred ~10 µs ops.

Weights are lists in :meth:`~rpf_torchrl.modules.ensemble._EnsembleTrunk.weights` order:
``[slot_0.weight, slot_0.bias, ..., ego.weight, ego.bias, joint.weight, joint.bias, head.weight,
head.bias]``, each ``[K, in, out]`` / ``[K, 1, out]``.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor


def _trunk_activations(
    W: List[Tensor], obs_KNO: Tensor, n_slot_layers: int, ego_dim: int, n_slots: int, slot_dim: int,
    dueling_C: Optional[Tensor],
) -> Tuple[Tensor, List[Tensor], Tensor, Tensor, Tensor]:
    """The trunk's output ``[K, N, A]`` and what its backward pass needs: the slot activations (input
    first, ``[K, N*n_slots, ·]`` each), the ego layer's output, the joint layer's input and output."""
    K, N = obs_KNO.shape[0], obs_KNO.shape[1]
    s = obs_KNO[:, :, ego_dim:].reshape(K, N * n_slots, slot_dim)
    slots: List[Tensor] = [s]
    for i in range(n_slot_layers):
        s = torch.relu_(torch.baddbmm(W[2 * i + 1], s, W[2 * i]))
        slots.append(s)
    i = 2 * n_slot_layers
    e = torch.relu_(torch.baddbmm(W[i + 1], obs_KNO[:, :, :ego_dim], W[i]))
    z = torch.cat([e, s.view(K, N, -1)], -1)
    j = torch.relu_(torch.baddbmm(W[i + 3], z, W[i + 2]))
    o = torch.baddbmm(W[i + 5], j, W[i + 4])
    if dueling_C is not None:
        o = torch.matmul(o, dueling_C)
    return o, slots, e, z, j


def _trunk(
    W: List[Tensor], obs_KNO: Tensor, n_slot_layers: int, ego_dim: int, n_slots: int, slot_dim: int,
    dueling_C: Optional[Tensor],
) -> Tensor:
    return _trunk_activations(W, obs_KNO, n_slot_layers, ego_dim, n_slots, slot_dim, dueling_C)[0]


def loss_and_grads(
    online: List[Tensor],
    target: List[Tensor],
    prior: List[Tensor],
    prior_scale: float,
    obs_KMO: Tensor,
    next_obs_KMO: Tensor,
    action_KM: Tensor,
    next_mask_KMA: Optional[Tensor],
    reward_KM: Tensor,
    terminated_KM: Tensor,
    gamma: float,
    delta: float,
    dueling_C: Optional[Tensor],
    n_slot_layers: int,
    ego_dim: int,
    n_slots: int,
    slot_dim: int,
    double_dqn: bool,
    delay_value: bool,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, List[Tensor]]:
    """``(loss, loss_per_member, td_error, q_mean, target_mean, grads)``; ``grads`` in ``online``'s order.

    ``prior`` empty means no prior; ``target`` is ignored unless ``delay_value``. Call under
    ``torch.no_grad()``.
    """
    K, M = obs_KMO.shape[0], obs_KMO.shape[1]
    has_prior = len(prior) > 0
    both_KNO = torch.cat([obs_KMO, next_obs_KMO], 1)  # [s, s']
    # One online pass over [s, s'] when the target needs the online f(s'); only the s half is differentiated.
    x_KNO = both_KNO if double_dqn or not delay_value else obs_KMO

    # ---- online forward, activations kept for the backward pass
    f_KNA, slots, e, z, j = _trunk_activations(online, x_KNO, n_slot_layers, ego_dim, n_slots, slot_dim, dueling_C)
    L = 2 * n_slot_layers
    ego = x_KNO[:, :, :ego_dim]

    # ---- targets (no gradient flows through any of this)
    if has_prior:
        p_KNA = _trunk(prior, both_KNO, n_slot_layers, ego_dim, n_slots, slot_dim, dueling_C)
        p_s, p_next = p_KNA[:, :M], p_KNA[:, M:]
        q_KMA = f_KNA[:, :M] + prior_scale * p_s
    else:
        p_next = torch.zeros(0)
        q_KMA = f_KNA[:, :M]
    if delay_value:
        f_next_target = _trunk(target, next_obs_KMO, n_slot_layers, ego_dim, n_slots, slot_dim, dueling_C)
    else:
        f_next_target = f_KNA[:, M:]
    q_next_target = f_next_target + prior_scale * p_next if has_prior else f_next_target
    if double_dqn:
        f_next_online = f_KNA[:, M:]
        q_next_pick = f_next_online + prior_scale * p_next if has_prior else f_next_online
    else:
        q_next_pick = q_next_target
    if next_mask_KMA is not None:
        # a row without any available action falls back to all actions (terminal s' only)
        mask = next_mask_KMA | ~next_mask_KMA.any(-1, keepdim=True)
        q_next_pick = q_next_pick.masked_fill(~mask, -3.0e38)
    a_star = q_next_pick.argmax(-1, keepdim=True)
    next_value_KM = q_next_target.gather(-1, a_star).squeeze(-1)
    y_KM = reward_KM + gamma * (~terminated_KM).to(reward_KM.dtype) * next_value_KM

    # ---- loss: sum over members of the mean Huber_δ over the member's batch
    a = action_KM.unsqueeze(-1)
    q_sa_KM = q_KMA.gather(-1, a).squeeze(-1)
    diff = q_sa_KM - y_KM
    absdiff = diff.abs()
    elementwise = torch.where(absdiff < delta, 0.5 * diff * diff, delta * (absdiff - 0.5 * delta))
    loss_per_member = elementwise.mean(-1)
    loss = loss_per_member.sum()

    # ---- backward (chain rule through the online f at s only)
    g_qsa = diff.clamp(-delta, delta) * (1.0 / M)
    g_o = torch.zeros(K, M, q_KMA.shape[-1], dtype=q_KMA.dtype, device=q_KMA.device)
    g_o.scatter_(-1, a, g_qsa.unsqueeze(-1))
    if dueling_C is not None:
        g_o = torch.matmul(g_o, dueling_C.t())
    grads: List[Tensor] = [torch.empty(0) for _ in range(len(online))]
    # the s' half of the online pass gets no gradient: every product below uses the first M rows
    j_M = j[:, :M]
    grads[L + 4] = torch.bmm(j_M.transpose(1, 2), g_o)
    grads[L + 5] = g_o.sum(1, keepdim=True)
    g_j = torch.ops.aten.threshold_backward(torch.bmm(g_o, online[L + 4].transpose(1, 2)), j_M, 0.0)
    grads[L + 2] = torch.bmm(z[:, :M].transpose(1, 2), g_j)
    grads[L + 3] = g_j.sum(1, keepdim=True)
    g_z = torch.bmm(g_j, online[L + 2].transpose(1, 2))
    eh = e.shape[-1]
    e_M = e[:, :M]
    g_e = torch.ops.aten.threshold_backward(g_z[:, :, :eh], e_M, 0.0)
    grads[L] = torch.bmm(ego[:, :M].transpose(1, 2), g_e)
    grads[L + 1] = g_e.sum(1, keepdim=True)
    MS = M * n_slots
    g_s = torch.ops.aten.threshold_backward(g_z[:, :, eh:].reshape(K, MS, -1), slots[n_slot_layers][:, :MS], 0.0)
    for l in range(n_slot_layers - 1, -1, -1):
        x = slots[l][:, :MS]
        grads[2 * l] = torch.bmm(x.transpose(1, 2), g_s)
        grads[2 * l + 1] = g_s.sum(1, keepdim=True)
        if l > 0:
            g_s = torch.ops.aten.threshold_backward(torch.bmm(g_s, online[2 * l].transpose(1, 2)), x, 0.0)

    td_error = absdiff.mean()
    return loss, loss_per_member, td_error, q_sa_KM.mean(), y_KM.mean(), grads


_scripted = None


def scripted_loss_and_grads():
    """:func:`loss_and_grads` compiled with TorchScript (once per process; the simulator's dynamics use
    TorchScript too). Where this torch build cannot script it (TorchScript is deprecated upstream), the
    same function runs eagerly: the same numbers, without the saving of per-op overhead."""
    global _scripted
    if _scripted is None:
        import warnings

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                _scripted = torch.jit.script(loss_and_grads)
        except Exception as e:  # noqa: BLE001 - any scripting failure: run eagerly
            warnings.warn(f"TorchScript unavailable for the analytic loss gradients ({e}); running them eagerly",
                          stacklevel=2)
            _scripted = loss_and_grads
    return _scripted
