"""Pure-tensor, batched dynamics of the intersection simulator.

Everything here is a function of tensors only (no Python branch on tensor values, no
``.item()``), written so that it runs eagerly, under TorchScript (``torch.jit.script``) and
under ``torch.compile``. :class:`~rpf_torchrl.envs.IntersectionEnv` owns the state and
calls :func:`decision_step` once per decision.

State layout: ``[B, V]`` tensors with ``V = 1 + 4`` columns: column 0 is the ego, columns
1..4 are the vehicle slots 1..4. Positions are *distances to go*, decreasing with time:

* ego (column 0): ``pos = -x_e`` (distance of the ego centre to x = 0, the centre of the
  intersection); the ego's distance to the crossing point of slot j is ``xl_j + pos_0`` where
  ``xl_j`` is the x coordinate of slot j's lane;
* others (columns 1..4): ``pos = p^c_o``, the distance of the vehicle centre to its crossing
  point with the ego lane (negative once past it). The crossing road is a ring of length
  ``ring`` for car following: a vehicle below ``-road_after`` re-enters at ``+road_before``.

Each row (ego or other) follows the Intelligent Driver Model (Treiber 2000) towards the
nearer of two obstacles: a *moving leader* (column ``lead``; for the ego the followed car j
projected onto the ego lane, for the others the vehicle ahead on the same lane) and a
*standing obstacle* at position ``sp0`` (for the ego: the start of the intersection under
'give way' and the fallback; for stopping vehicles: their stop line until they have waited
``stop_duration``).
"""

from __future__ import annotations

from typing import List, Tuple

import torch
from torch import Tensor

__all__ = ["decision_step", "build_observation"]

_INF = float("inf")


def decision_step(
    pos: Tensor,
    vel: Tensor,
    acc: Tensor,
    wait: Tensor,
    action: Tensor,
    legal: Tensor,
    live: Tensor,
    lead_ep: Tensor,
    cpen_ep: Tensor,
    sp0_ep: Tensor,
    inv_v0: Tensor,
    wait_dt: Tensor,
    xl: Tensor,
    sp_give: Tensor,
    goal_pos: Tensor,
    col_m: Tensor,
    col_c: Tensor,
    col_tb: Tensor,
    col_t: Tensor,
    col_lo: Tensor,
    col_wrap: Tensor,
    act_lo: Tensor,
    act_hi: Tensor,
    act_jl: Tensor,
    act_cpen: Tensor,
    act_give: Tensor,
    n_sub: int,
    dt: float,
    ring: float,
    s0: float,
    amax: float,
    k_dv: float,
    delta: float,
    stop_duration: float,
    near_stop: float,
    r_coll: float,
    pen_coef: float,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Simulate one decision (``n_sub`` simulation steps) for every row.

    Args (``B`` rows, ``V = 5`` columns, ``N = 4`` slots, ``A = 7`` actions):
        pos, vel, acc, wait: ``[B, V]`` state (``wait``: time spent standing at the stop line).
        action: ``[B]`` int64, the decision of each row (0..6).
        legal: ``[B, A]`` bool, legal actions of each row.
        live: ``[B, 1]`` bool, rows that were not done before this step (others are frozen).
        lead_ep, cpen_ep, sp0_ep, inv_v0, wait_dt: ``[B, V]`` per-episode per-vehicle constants
            (leader column; gap offset −L or +inf for "no leader"; standing obstacle position or
            −inf; 1/desired speed; dt for stopping vehicles, 0 otherwise). Column 0 is overwritten
            from the action.
        xl: ``[B, N]`` x of each slot's crossing point (+inf for an empty slot).
        sp_give: ``[B, 1]`` ego standing-obstacle position for 'give way' (start of the intersection).
        goal_pos: ``[B, 1]`` ego ``pos`` at which the goal is reached.
        col_*: ``[V]`` per-column constants (raw-distance factor, wrap constant, behind time gap,
            IDM time gap, lower acceleration bound, wrap threshold).
        act_*: ``[A]`` per-action constants of the ego (acceleration bounds, jerk step bound,
            gap offset, whether a standing obstacle at the intersection start is used).

    Returns:
        ``(pos, vel, acc, wait, reward [B,1], collision [B,1], goal [B,1], n_steps [B,1],
        violation [B])`` where ``n_steps`` is the number of simulation steps actually taken by
        each row (fewer than ``n_sub`` when it terminated) and ``violation`` flags live rows whose
        action is out of range or masked.
    """
    B = pos.shape[0]
    _INF = float("inf")
    a_c = action.clamp(0, 6)
    ok = legal.gather(1, a_c.unsqueeze(1)).squeeze(1)
    violation = ((action < 0) | (action > 6) | ~ok) & live.squeeze(1)

    # ---- ego column from the action ---------------------------------------------------
    is_follow = (a_c >= 2) & (a_c <= 5)
    j = (a_c - 2).clamp(0, 3)
    ego_lead = torch.where(is_follow, j + 1, torch.zeros_like(j)).unsqueeze(1)
    ego_off = torch.where(is_follow.unsqueeze(1), xl.gather(1, j.unsqueeze(1)), torch.zeros_like(sp_give))
    ego_sp0 = torch.where(act_give[a_c].unsqueeze(1), sp_give, torch.full_like(sp_give, -_INF))
    lead = torch.cat([ego_lead, lead_ep[:, 1:]], 1)
    off = torch.cat([ego_off, torch.zeros_like(pos[:, 1:])], 1)
    cpen = torch.cat([act_cpen[a_c].unsqueeze(1), cpen_ep[:, 1:]], 1)
    sp0 = torch.cat([ego_sp0, sp0_ep[:, 1:]], 1)
    lo = torch.cat([act_lo[a_c].unsqueeze(1), col_lo[1:].expand(B, -1)], 1)
    hi = torch.cat([act_hi[a_c].unsqueeze(1), torch.full_like(pos[:, 1:], _INF)], 1)
    jl = torch.cat([act_jl[a_c].unsqueeze(1), torch.full_like(pos[:, 1:], _INF)], 1)
    njl = -jl
    half_dt = 0.5 * dt

    pos0, vel0, acc0, wait0 = pos, vel, acc, wait
    pos_l: List[Tensor] = []
    vel_l: List[Tensor] = []
    acc_l: List[Tensor] = []
    da_l: List[Tensor] = []
    for _ in range(n_sub):
        # gap to the moving leader (ring distance for the others; projected car j for the ego)
        raw = pos - pos.gather(1, lead) + off
        lv = vel.gather(1, lead)
        alt = torch.addcmul(raw * col_m + col_c, col_tb, vel)
        gd = (torch.where(raw < 0, alt, raw) + cpen).clamp_min(1e-3)
        # gap to the standing obstacle, if any and not yet passed / waited out
        gs = pos - sp0
        gs = torch.where((gs > 0) & (wait < stop_duration), gs, torch.full_like(gs, _INF))
        gap = torch.minimum(gd, gs)
        vl = torch.where(gs < gd, torch.zeros_like(lv), lv)
        # IDM
        ss = (vel * torch.add(col_t, vel - vl, alpha=k_dv)).clamp_min(0.0) + s0
        a_idm = amax * (1.0 - (vel * inv_v0).pow(delta) - (ss / gap).square())
        # acceleration and jerk limits (only the ego has finite jerk limits)
        da = (torch.clamp(a_idm, lo, hi) - acc).clamp(njl, jl)
        acc = acc + da
        vnew = torch.add(vel, acc, alpha=dt).clamp_min(0.0)
        pos = torch.sub(pos, vel + vnew, alpha=half_dt)
        vel = vnew
        # stopping vehicles count the time they stand at their stop line
        wait = torch.where((gs < near_stop) & (vnew < 0.05), wait + wait_dt, wait)
        # re-entry at the start of the road (constant flow)
        wrapped = pos < col_wrap
        pos = torch.where(wrapped, pos + ring, pos)
        wait = torch.where(wrapped, torch.zeros_like(wait), wait)
        pos_l.append(pos)
        vel_l.append(vel)
        acc_l.append(acc)
        da_l.append(da[:, 0])

    P = torch.stack(pos_l, 1)  # [B, S, V]
    pe = P[:, :, :1]
    coll_BS = (((pe + xl.unsqueeze(1)).abs() < r_coll) & (P[:, :, 1:].abs() < r_coll)).any(-1)
    goal_BS = P[:, :, 0] <= goal_pos
    ev = coll_BS | goal_BS
    cum = ev.cumsum(1)
    before = cum == 0
    first = ev & (cum == 1)
    jerk_pen = (torch.stack(da_l, 1).square() * before).sum(1, keepdim=True) * pen_coef
    coll = (coll_BS & first).any(1, keepdim=True)
    ended = ev.any(1, keepdim=True)
    goal = ended & ~coll
    k = before.sum(1, keepdim=True)  # index of the terminal step, or n_sub if none
    n_steps = torch.where(ended, k + 1, k)
    idx = k.clamp_max(n_sub - 1).unsqueeze(2).expand(B, 1, P.shape[2])
    pos_f = P.gather(1, idx).squeeze(1)
    vel_f = torch.stack(vel_l, 1).gather(1, idx).squeeze(1)
    acc_f = torch.stack(acc_l, 1).gather(1, idx).squeeze(1)
    reward = (goal.to(pos.dtype) - coll.to(pos.dtype)) - jerk_pen
    pos_f = torch.where(live, pos_f, pos0)
    vel_f = torch.where(live, vel_f, vel0)
    acc_f = torch.where(live, acc_f, acc0)
    wait_f = torch.where(live, wait, wait0)
    reward = torch.where(live, reward, torch.zeros_like(reward))
    coll = coll & live
    goal = goal & live
    n_steps = torch.where(live, n_steps, torch.zeros_like(n_steps))
    return pos_f, vel_f, acc_f, wait_f, reward, coll, goal, n_steps, violation


def build_observation(
    pos: Tensor,
    vel: Tensor,
    acc: Tensor,
    xl: Tensor,
    active: Tensor,
    goal_pos: Tensor,
    half_extent: float,
    ego_scale: Tensor,
    slot_scale: Tensor,
) -> Tensor:
    """Normalised observation ``[B, 27]`` in [-1, 1].

    ``[p^g_e, v_e, a_e]`` then, for slots j = 1..4, ``[p^{s,j}_e, p^{c,j}_e, p^{s,j}_o, p^{c,j}_o,
    v^j_o, a^j_o]`` (all −1 for an empty slot). ``half_extent`` = lane_width/2 + vehicle_length/2
    converts a centre distance to a crossing point into the front bumper's distance to the lane
    edge (the start of the intersection).
    """
    pe = pos[:, :1]
    ego = torch.cat([pe - goal_pos, vel[:, :1], acc[:, :1]], 1) * ego_scale
    pce = xl + pe
    pco = pos[:, 1:]
    slots = torch.stack([pce - half_extent, pce, pco - half_extent, pco, vel[:, 1:], acc[:, 1:]], 2)
    slots = torch.where(active.unsqueeze(2), (slots * slot_scale).clamp(-1.0, 1.0), torch.full_like(slots, -1.0))
    return torch.cat([ego.clamp(-1.0, 1.0), slots.flatten(1)], 1)


def sample_episodes(
    U: Tensor,
    scen_cum: Tensor,
    scen_code: Tensor,
    n_min: int,
    n_max: int,
    lane_width: float,
    length: float,
    goal_distance: float,
    ego_d_min: float,
    ego_d_max: float,
    other_d_min: float,
    other_d_max: float,
    spawn_gap: float,
    speed_min: float,
    speed_max: float,
    ood_speed: float,
    stop_probability: float,
    top_probability: float,
    dt: float,
    ego_speed: float,
    ego_v0: float,
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Draw new episodes from uniforms ``U`` ``[B, 19]`` (always all 19 used, in the same order).

    Column use: 0 scenario, 1 number of vehicles N, 2 ego start distance, 3..6 slot start
    positions, 7..10 desired speeds, 11..14 stop intentions, 15..18 lanes (bidirectional only).
    ``ood_speed <= 0`` means "no OOD speed" (the drawn speeds are kept).

    Slots 0..N-1 (observation slots 1..N) are the generated vehicles in generation order. On each
    lane the start positions are uniform over the configurations in [other_d_min, other_d_max]
    whose centres are at least ``spawn_gap`` apart (sorted-uniform trick), so vehicles never spawn
    overlapping; a slot's position is independent of its index.

    Returns ``(scen_n [B,2] (scenario code, N), pos, vel, lead, cpen, sp0, inv_v0, wait_dt
    (all [B,V]), xl [B,N], flags [B,N,3] (active, from_top, stop), desired [B,N],
    geo [B,2] (sp_give, goal_pos))``.
    """
    B = U.shape[0]
    NV = 4
    inf = float("inf")
    sidx = (U[:, 0:1] >= scen_cum[:-1].unsqueeze(0)).sum(1)
    scenario = scen_code[sidx]
    is_bi = (scenario == 1).unsqueeze(1)
    n = (n_min + (U[:, 1] * float(n_max - n_min + 1)).floor().to(torch.int64)).clamp(n_min, n_max)
    slot = torch.arange(NV, device=U.device).unsqueeze(0)
    active = slot < n.unsqueeze(1)
    half_w = 0.5 * lane_width
    from_top = torch.where(is_bi, U[:, 15:19] < top_probability, torch.ones_like(active))
    x_lane = torch.where(from_top, torch.full_like(U[:, 15:19], -half_w), torch.full_like(U[:, 15:19], half_w))
    x_lane = torch.where(is_bi, x_lane, torch.zeros_like(x_lane))
    xl = torch.where(active, x_lane, torch.full_like(x_lane, inf))
    zero1 = torch.zeros_like(U[:, :1])
    x_first = torch.where(is_bi, zero1 - half_w, zero1)
    x_last = torch.where(is_bi, zero1 + half_w, zero1)
    pos_e = (ego_d_min + U[:, 2:3] * (ego_d_max - ego_d_min)) - x_first
    sp_give = 0.5 * length - (x_first - half_w)
    goal_pos = -(x_last + goal_distance)
    # spawn positions on each lane with a minimum gap
    u = U[:, 3:7]
    same = (from_top.unsqueeze(2) == from_top.unsqueeze(1)) & active.unsqueeze(2) & active.unsqueeze(1)
    rank = (same & (u.unsqueeze(1) < u.unsqueeze(2))).sum(2)
    n_lane = same.sum(2)
    span = ((other_d_max - other_d_min) - (n_lane - 1).clamp_min(0).to(u.dtype) * spawn_gap).clamp_min(0.0)
    pos_o = other_d_min + u * span + rank.to(u.dtype) * spawn_gap
    # leader = cyclic predecessor on the same lane (the order on a ring lane never changes)
    target = torch.remainder(rank - 1, n_lane.clamp_min(1))
    match = same & (rank.unsqueeze(1) == target.unsqueeze(2))
    lead_o = match.to(torch.int64).argmax(2) + 1
    has_lead = active & (n_lane > 1)
    cpen_o = torch.where(has_lead, torch.full_like(u, -length), torch.full_like(u, inf))
    desired = speed_min + U[:, 7:11] * (speed_max - speed_min)
    if ood_speed > 0:
        desired = torch.full_like(desired, ood_speed)
    stop = (U[:, 11:15] < stop_probability) & active
    half_ext = half_w + 0.5 * length
    sp0_o = torch.where(stop, torch.full_like(u, half_ext), torch.full_like(u, -inf))
    wait_dt_o = torch.where(stop, torch.full_like(u, dt), torch.zeros_like(u))
    pos = torch.cat([pos_e, pos_o], 1)
    vel = torch.cat([torch.full_like(pos_e, ego_speed), desired], 1)
    lead = torch.cat([torch.zeros_like(lead_o[:, :1]), lead_o], 1)
    cpen = torch.cat([zero1, cpen_o], 1)
    sp0 = torch.cat([zero1, sp0_o], 1)
    inv_v0 = torch.cat([torch.full_like(pos_e, 1.0 / ego_v0), 1.0 / desired], 1)
    wait_dt = torch.cat([zero1, wait_dt_o], 1)
    scen_n = torch.stack([scenario, n], 1)
    flags = torch.stack([active, from_top, stop], 2)
    geo = torch.cat([sp_give, goal_pos], 1)
    return scen_n, pos, vel, lead, cpen, sp0, inv_v0, wait_dt, xl, flags, desired, geo
