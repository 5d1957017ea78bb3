"""Pure-tensor, batched dynamics of the intersection simulator.

Everything here is a function of tensors only (no Python branch on tensor values, no
``.item()``), written so that it runs eagerly, under TorchScript (``torch.jit.script``, the
default: it removes most of the per-op Python overhead that dominates at small batch sizes)
and under ``torch.compile``. :class:`~rpf_torchrl.envs.IntersectionEnv` owns the state and
calls :func:`sample_episodes` at reset and :func:`decision_step` once per decision.

State layout: ``[B, V]`` tensors with ``V = 1 + 4`` columns: column 0 is the ego, columns
1..4 are the vehicle slots 1..4. Positions are *distances to go*, decreasing with time:

* ego (column 0): ``pos = -x_e`` (minus the x of the ego centre; x = 0 is the centre of the
  intersection), so the ego's distance to the crossing point of slot j is ``xl_j + pos_0``
  where ``xl_j`` is the x of slot j's lane centre;
* others (columns 1..4): ``pos = p^c_o``, the distance of the vehicle centre to its crossing
  point with the ego lane (negative once past it). The crossing road is a ring of length
  ``road_before + road_after`` for car following; a vehicle below ``-road_after`` re-enters at
  the start (checked once per decision; until then it just drives on beyond the road end).

Every row (ego or other) follows the Intelligent Driver Model (Treiber et al. 2000),
``a = a_max [1 - (v/v0)^δ - (s*/s)²]``, ``s* = s0 + max(0, vT + vΔv/(2√(ab)))``, towards the
nearer of two obstacles:

* a *moving leader* (column ``lead``): for the others the vehicle ahead on the same lane
  (cyclic order on the ring, fixed per episode); for the ego under 'follow car j' car j
  projected onto the ego lane, gap ``p^{c,j}_e - p^{c,j}_o - L``, or ``T_b v_e`` (time gap 0.5 s)
  when car j is farther from its crossing than the ego is;
* a *standing obstacle* at position ``sp0``: for the ego under 'give way' and the fallback the
  start of the intersection (front bumper at the near edge of the first crossing lane); for
  stopping vehicles their stop line (front bumper at the ego lane's edge) until they have
  stood there ``stop_duration`` s. An obstacle already passed is ignored (an ego that has
  entered the intersection drives on: give way then behaves like take way).

Per-decision parameters ``prm`` (``[B, 7, V]``; the ego column is taken from a per-episode
table indexed by the action): 0 ``thr`` (raw leader distance below which the leader counts as
"behind"), 1 ``alt_c`` (constant of the distance used then), 2 ``cpen`` (added to the leader
distance to get the gap; +inf when there is no leader), 3 ``sp0``, 4 ``lo`` / 5 ``hi``
(acceleration bounds), 6 ``jl`` (largest acceleration change per step = j_max·Δτ; +inf
without jerk limit).
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor

__all__ = ["decision_step", "build_observation", "sample_episodes", "N_PARAMS", "FAR"]

#: number of per-decision parameters per column (see the module docstring)
N_PARAMS = 7
#: x coordinate used for the lane of an empty slot ("far away": never interacts, never NaN)
FAR = 1.0e4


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
    v^j_o, a^j_o]``, each multiplied by its scale and clamped; an empty slot is all −1.
    ``half_extent`` = lane_width/2 + vehicle_length/2 turns a centre distance to a crossing point
    into the front bumper's distance to the near lane edge (the start of the intersection).
    """
    pe = pos[:, :1]
    ego = torch.cat([pe - goal_pos, vel[:, :1], acc[:, :1]], 1) * ego_scale
    pce = xl + pe
    pco = pos[:, 1:]
    slots = torch.stack([pce - half_extent, pce, pco - half_extent, pco, vel[:, 1:], acc[:, 1:]], 2)
    slots = torch.where(active.unsqueeze(2), (slots * slot_scale).clamp(-1.0, 1.0), torch.full_like(slots, -1.0))
    return torch.cat([ego.clamp(-1.0, 1.0), slots.flatten(1)], 1)


def decision_step(
    pos: Tensor,
    vel: Tensor,
    acc: Tensor,
    wait: Tensor,
    action: Tensor,
    legal: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    collision: Tensor,
    goal_reached: Tensor,
    sim_steps: Tensor,
    ego_tab: Tensor,
    ego_lead_tab: Tensor,
    prm_o: Tensor,
    lead_o: Tensor,
    inv_v0: Tensor,
    wait_dt: Tensor,
    xl: Tensor,
    active: Tensor,
    goal_pos: Tensor,
    col_m: Tensor,
    col_tb: Tensor,
    col_t: Tensor,
    col_wrap: Tensor,
    ego_scale: Tensor,
    slot_scale: Tensor,
    n_sub: int,
    n_sub_B: Optional[Tensor],
    max_steps: int,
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
    half_extent: float,
) -> Tuple[List[Tensor], Tensor, Tensor]:
    """Simulate one decision (``n_sub`` simulation steps of ``dt``) for every row.

    Shapes: ``B`` rows, ``V = 5`` columns, ``N = 4`` slots, ``A = 7`` actions, ``F = 7`` params.

    Args:
        pos, vel, acc, wait: ``[B, V]`` state (``wait``: time a stopping vehicle has stood at its line).
        action: ``[B]`` int64 decisions (0..6). legal: ``[B, A]`` bool legal actions.
        terminated, truncated, collision, goal_reached: ``[B, 1]`` bool flags before the step; rows
            already done are not simulated (their state is returned unchanged, reward 0).
        sim_steps: ``[B]`` int64 simulation steps taken so far in the episode.
        ego_tab: ``[B, A, F]`` ego parameters per action; ego_lead_tab: ``[B, A]`` ego leader column.
        prm_o: ``[B, F, N]`` parameters of the others; lead_o: ``[B, N]`` their leader columns.
        inv_v0: ``[B, V]`` a_max^(1/δ)/v0 (IDM free-road term folded with a_max).
        wait_dt: ``[B, V]`` 1 for stopping vehicles, 0 otherwise. xl: ``[B, N]`` lane x per slot.
        active: ``[B, N]`` bool occupied slots. goal_pos: ``[B, 1]`` ego ``pos`` of the goal.
        col_m, col_tb, col_t, col_wrap: ``[V]`` per-column constants (leader-distance factor,
            behind time gap, √a_max-scaled IDM time gap, re-entry threshold).

    Returns:
        ``(new, obs, violation)``: ``new`` = [pos, vel, acc, wait, reward [B,1], collision, goal,
        terminated, truncated, done ([B,1] bool), sim_steps [B]]; ``obs`` ``[B, 27]``;
        ``violation`` ``[B]`` bool, live rows whose action is out of range or masked.
    """
    B = pos.shape[0]
    V = pos.shape[1]
    inf_t = torch.full_like(pos, float("inf"))
    ninf_t = -inf_t
    zero_t = torch.zeros_like(pos)
    live = ~(terminated | truncated)
    a_c = action.clamp(0, 6)
    violation = ((action != a_c) | ~legal.gather(1, a_c.unsqueeze(1)).squeeze(1)) & live.squeeze(1)

    # ---- per-decision parameters: ego column from the action, others from the episode ------
    row = ego_tab.gather(1, a_c.view(B, 1, 1).expand(B, 1, ego_tab.shape[2])).transpose(1, 2)
    prm = torch.cat([row, prm_o], 2)
    thr, alt_c, cpen, sp0, lo, hi, jl = prm.unbind(1)
    lead = torch.cat([ego_lead_tab.gather(1, a_c.unsqueeze(1)), lead_o], 1)
    sp0 = torch.where(wait < stop_duration, sp0, ninf_t)
    njl = -jl
    half_dt = 0.5 * dt
    sq_a = amax**0.5
    s0s = s0 * sq_a
    k_s = k_dv * sq_a

    pos_l: List[Tensor] = [pos]
    vel_l: List[Tensor] = [vel]
    acc_l: List[Tensor] = [acc]
    da_l: List[Tensor] = []
    p, v, a = pos, vel, acc
    for _ in range(n_sub):
        # moving leader: gap to the vehicle ahead (ring) or to the projected car j (ego)
        raw = p - p.gather(1, lead)
        lv = v.gather(1, lead)
        alt = torch.addcmul(torch.addcmul(alt_c, raw, col_m), col_tb, v)
        gd = (torch.where(raw < thr, alt, raw) + cpen).clamp_min(1e-3)
        # standing obstacle (intersection start for give way / fallback, stop line), if ahead
        gs = p - sp0
        gs = torch.where(gs > 0, gs, inf_t)
        to_obstacle = gs < gd
        gap = torch.where(to_obstacle, gs, gd)
        dv = torch.where(to_obstacle, v, v - lv)
        # IDM, a_max folded in: a = a_max - (v a_max^(1/δ)/v0)^δ - (√a_max s*/s)²
        ss = (v * torch.add(col_t, dv, alpha=k_s)).clamp_min(0.0) + s0s
        a_idm = (amax - (v * inv_v0).pow(delta)) - (ss / gap).square()
        # acceleration and jerk limits (only the ego has finite jerk limits)
        da = (torch.clamp(a_idm, lo, hi) - a).clamp(njl, jl)
        a = a + da
        v_new = torch.add(v, a, alpha=dt).clamp_min(0.0)
        p = torch.sub(p, v + v_new, alpha=half_dt)
        v = v_new
        pos_l.append(p)
        vel_l.append(v)
        acc_l.append(a)
        da_l.append(da)

    # ---- events over the decision's steps: first collision / goal ends the episode ---------
    P = torch.stack(pos_l, 1)  # [B, S+1, V]; index 0 = state before the step
    Pn = P[:, 1:]
    pe = Pn[:, :, :1]
    coll_BS = (((pe + xl.unsqueeze(1)).abs() < r_coll) & (Pn[:, :, 1:].abs() < r_coll)).any(2)
    ev = coll_BS | (Pn[:, :, 0] <= goal_pos)
    if n_sub_B is not None:  # rows with fewer steps (seed groups at different phases) ignore the extra ones
        valid = torch.arange(n_sub, device=pos.device).unsqueeze(0) < n_sub_B.unsqueeze(1)
        ev = ev & valid
        before = (ev.cumsum(1) == 0) & valid
    else:
        before = ev.cumsum(1) == 0
    cum = ev.cumsum(1)
    jerk_pen = (torch.stack(da_l, 1)[:, :, 0].square() * before).sum(1, keepdim=True) * pen_coef
    coll = (coll_BS & ev & (cum == 1)).any(1, keepdim=True) & live
    ended = ev.any(1, keepdim=True) & live
    goal = ended & ~coll
    # index (in the history) of the state to keep: the terminal step, the last step, or 0 if done
    if n_sub_B is None:
        k = ((before.sum(1, keepdim=True) + 1).clamp_max(n_sub)) * live
    else:
        k = torch.minimum(before.sum(1, keepdim=True) + 1, n_sub_B.unsqueeze(1)) * live
    H = torch.cat([P, torch.stack(vel_l, 1), torch.stack(acc_l, 1)], 2)
    Hk = H.gather(1, k.unsqueeze(2).expand(B, 1, 3 * V)).squeeze(1)
    pos_f, vel_f, acc_f = Hk.split(V, 1)
    vel_f = vel_f.contiguous()  # contiguous state (stable strides: no torch.compile recompiles)
    acc_f = acc_f.contiguous()
    reward = torch.where(live, (goal.to(pos.dtype) - coll.to(pos.dtype)) - jerk_pen, zero_t[:, :1])
    # stopping vehicles count the time they stand at their stop line (once per decision)
    gsf = pos_f - sp0
    standing = (gsf > 0) & (gsf < near_stop) & (vel_f < 0.05)
    if n_sub_B is None:
        wait_f = torch.where(standing, wait + wait_dt * (float(n_sub) * dt), wait)
    else:  # the same float32 value per row as float(n_sub) * dt
        t_dec = (n_sub_B.to(torch.float64) * dt).to(pos.dtype).unsqueeze(1)
        wait_f = torch.where(standing, wait + wait_dt * t_dec, wait)
    # re-entry at the start of the road (constant flow)
    wrapped = pos_f < col_wrap
    pos_f = torch.where(wrapped, pos_f + ring, pos_f)
    wait_f = torch.where(wrapped, zero_t, wait_f)

    sim_new = sim_steps + k.squeeze(1)
    term_new = terminated | coll | goal
    trunc_new = truncated | (live & ~ended & (sim_new.unsqueeze(1) >= max_steps))
    obs = build_observation(pos_f, vel_f, acc_f, xl, active, goal_pos, half_extent, ego_scale, slot_scale)
    new = [
        pos_f,
        vel_f,
        acc_f,
        wait_f,
        reward,
        collision | coll,
        goal_reached | goal,
        term_new,
        trunc_new,
        term_new | trunc_new,
        sim_new,
    ]
    return new, obs, violation


def sample_episodes(
    U: Tensor,
    scen_cum: Tensor,
    scen_code: Tensor,
    act_lo: Tensor,
    act_hi: Tensor,
    act_jl: Tensor,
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
    ego_speed: float,
    ego_v0: float,
    ring: float,
    other_max_decel: float,
    amax: float,
    delta: float,
) -> List[Tensor]:
    """Draw new episodes from uniforms ``U`` ``[B, 19]`` (all 19 columns always used, in order).

    Column use: 0 scenario, 1 number of vehicles N, 2 ego start distance, 3..6 slot start
    positions, 7..10 desired speeds, 11..14 stop intentions, 15..18 lanes (bidirectional only).
    ``ood_speed <= 0`` means no OOD speed; otherwise it replaces every drawn desired speed (the
    draws are the same, so a seed gives the same scenarios with only the speeds changed).

    Slots 0..N-1 (observation slots 1..N) are the vehicles in generation order. On each lane the
    start positions are uniform over the configurations in [other_d_min, other_d_max] whose
    centres are at least ``spawn_gap`` apart (sorted-uniform trick), so vehicles never spawn
    overlapping and a slot's position does not depend on its index.

    Returns the list ``[scenario [B], n [B], pos, vel, inv_v0, wait_dt (all [B,V]), xl [B,N],
    active, from_top, stop ([B,N] bool), desired [B,N], sp_give [B,1], goal_pos [B,1],
    ego_tab [B,A,F], ego_lead_tab [B,A], prm_o [B,F,N], lead_o [B,N], legal [B,A]]``.
    """
    NV = 4
    inf = float("inf")
    sidx = (U[:, 0:1] >= scen_cum[:-1].unsqueeze(0)).sum(1)
    scenario = scen_code[sidx]
    is_bi = (scenario == 1).unsqueeze(1)
    n = (n_min + (U[:, 1] * float(n_max - n_min + 1)).floor().to(torch.int64)).clamp(n_min, n_max)
    slot = torch.arange(NV, device=U.device).unsqueeze(0)
    active = slot < n.unsqueeze(1)
    half_w = 0.5 * lane_width
    ul = U[:, 15:19]
    from_top = torch.where(is_bi, ul < top_probability, torch.ones_like(active))
    x_lane = torch.where(from_top, torch.full_like(ul, -half_w), torch.full_like(ul, half_w))
    x_lane = torch.where(is_bi, x_lane, torch.zeros_like(ul))
    xl = torch.where(active, x_lane, torch.full_like(ul, 1.0e4))  # FAR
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
    desired = speed_min + U[:, 7:11] * (speed_max - speed_min)
    if ood_speed > 0:
        desired = torch.full_like(desired, ood_speed)
    stop = (U[:, 11:15] < stop_probability) & active
    half_ext = half_w + 0.5 * length
    full_o = torch.ones_like(u)
    prm_o = torch.stack(
        [
            torch.zeros_like(u),  # thr
            full_o * ring,  # alt_c
            torch.where(has_lead, full_o * -length, full_o * inf),  # cpen
            torch.where(stop, full_o * half_ext, full_o * -inf),  # sp0 (stop line)
            full_o * -other_max_decel,  # lo
            full_o * inf,  # hi
            full_o * inf,  # jl
        ],
        1,
    )
    # ego parameter table, one row per action: 0 take way, 1 give way, 2..5 follow car 1..4, 6 fallback
    A = act_lo.shape[0]
    B = U.shape[0]
    a_idx = torch.arange(A, device=U.device)
    is_follow = ((a_idx >= 2) & (a_idx <= 5)).unsqueeze(0)
    is_give = ((a_idx == 1) | (a_idx == 6)).unsqueeze(0)
    xl_a = torch.cat([zero1, zero1, xl, zero1], 1)  # [B, A]
    full_e = torch.ones(B, A, dtype=U.dtype, device=U.device)
    ego_tab = torch.stack(
        [
            torch.where(is_follow, -xl_a, 0.0 * full_e),  # thr
            torch.where(is_follow, length - xl_a, length * full_e),  # alt_c
            torch.where(is_follow, xl_a - length, inf * full_e),  # cpen
            torch.where(is_give, sp_give.expand(B, A), -inf * full_e),  # sp0 (start of the intersection)
            act_lo.unsqueeze(0).expand(B, A),
            act_hi.unsqueeze(0).expand(B, A),
            act_jl.unsqueeze(0).expand(B, A),
        ],
        2,
    )
    ego_lead_tab = torch.where(is_follow, a_idx.unsqueeze(0) - 1, torch.zeros_like(a_idx).unsqueeze(0)).expand(B, A)
    scale = amax ** (1.0 / delta)
    pos = torch.cat([pos_e, pos_o], 1)
    vel = torch.cat([zero1 + ego_speed, desired], 1)
    inv_v0 = torch.cat([zero1 + scale / ego_v0, scale / desired], 1)
    wait_dt = torch.cat([zero1, stop.to(U.dtype)], 1)
    legal = torch.cat([torch.ones_like(active[:, :2]), active, torch.ones_like(active[:, :1])], 1)
    return [
        scenario,
        n,
        pos,
        vel,
        inv_v0,
        wait_dt,
        xl,
        active,
        from_top,
        stop,
        desired,
        sp_give,
        goal_pos,
        ego_tab,
        ego_lead_tab.contiguous(),
        prm_o,
        lead_o,
        legal,
    ]
