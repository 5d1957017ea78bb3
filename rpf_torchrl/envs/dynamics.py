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
  stood there ``stop_duration`` s. An obstacle already passed is ignored (``give_way_past_stop=
  'drive_on'``, the default: an ego that has entered the intersection drives on, give way then
  behaves like take way), or, for the ego under ``'brake'``, stays as a gap of 1e-3 m (it brakes
  as hard as its action allows, to a stop inside the intersection).

A vehicle at rest realises no negative acceleration: when a step's speed would fall below 0,
the speed is 0 and the acceleration state 0 (a braking command holds it), and that step's
acceleration change is not charged as jerk. The jerk limit acts on the change from the
acceleration realised at the previous step.

Per-decision parameters ``prm`` (``[B, 7, V]``; the ego column is taken from a per-episode
table indexed by the action): 0 ``thr`` (raw leader distance below which the leader counts as
"behind"), 1 ``alt_c`` (constant of the distance used then), 2 ``cpen`` (added to the leader
distance to get the gap; +inf when there is no leader), 3 ``sp0``, 4 ``lo`` / 5 ``hi``
(acceleration bounds), 6 ``jl`` (largest acceleration change per step = j_max·Δτ; +inf
without jerk limit).
"""


from typing import List, NamedTuple, Optional, Tuple

import torch
from torch import Tensor

__all__ = [
    "decision_step",
    "build_observation",
    "sample_episodes",
    "StepConstants",
    "EpisodeParams",
    "State",
    "StepResult",
    "SampleParams",
    "Scenario",
    "N_PARAMS",
    "FAR",
]

#: number of per-decision parameters per column (see the module docstring)
N_PARAMS = 7
#: x coordinate used for the lane of an empty slot ("far away": never interacts, never NaN)
FAR = 1.0e4


class StepConstants(NamedTuple):
    """Constants of :func:`decision_step`, fixed for the env's life (from the config)."""

    col_m: Tensor  # [V] leader-distance factor per column (0 for the ego, 1 for the others)
    col_tb: Tensor  # [V] 'behind' time gap (ego: follow_behind_time_gap; others 0)
    col_t: Tensor  # [V] IDM time gap × √a_max
    col_wrap: Tensor  # [V] re-entry threshold (−inf for the ego)
    col_passed: Tensor  # [V] gap to a standing obstacle already passed (+inf: ignored; ego 1e-3 under 'brake')
    ego_scale: Tensor  # [3] observation scales of the ego features
    slot_scale: Tensor  # [6] observation scales of a slot's features
    max_steps: int  # simulation steps before the timeout
    dt: float  # simulation step Δτ (s)
    ring: float  # length of the crossing road's ring (m)
    s0: float  # IDM jam distance
    amax: float  # IDM maximum acceleration a
    k_dv: float  # 1 / (2√(ab)), the IDM's Δv factor
    delta: float  # IDM exponent δ
    stop_duration: float  # time a stopping vehicle stands at its line (s)
    near_stop: float  # "stands at its line" within this distance of it (m)
    r_coll: float  # collision threshold of the centre distances (m)
    pen_coef: float  # jerk penalty per (Δa)² of a simulation step
    half_extent: float  # lane_width/2 + vehicle_length/2


class EpisodeParams(NamedTuple):
    """Per-episode tensors drawn by :func:`sample_episodes` and read by :func:`decision_step`."""

    ego_tab: Tensor  # [B, A, F] ego parameters per action
    ego_lead_tab: Tensor  # [B, A] ego leader column per action
    prm_o: Tensor  # [B, F, N] parameters of the others
    lead_o: Tensor  # [B, N] their leader columns
    inv_v0: Tensor  # [B, V] a_max^(1/δ)/v0
    wait_dt: Tensor  # [B, V] 1 for stopping vehicles, 0 otherwise
    xl: Tensor  # [B, N] lane x per slot (FAR when empty)
    active: Tensor  # [B, N] bool occupied slots
    goal_pos: Tensor  # [B, 1] ego pos of the goal
    legal: Tensor  # [B, A] bool legal actions


class State(NamedTuple):
    """Dynamic state of every row (``[B, V]`` with column 0 the ego, flags ``[B, 1]``)."""

    pos: Tensor
    vel: Tensor
    acc: Tensor
    wait: Tensor  # time a stopping vehicle has stood at its line
    collision: Tensor
    goal_reached: Tensor
    terminated: Tensor
    truncated: Tensor
    sim_steps: Tensor  # [B] int64 simulation steps taken in the episode


class StepResult(NamedTuple):
    """What :func:`decision_step` returns."""

    state: State
    reward: Tensor  # [B, 1]
    done: Tensor  # [B, 1] bool
    observation: Tensor  # [B, 27]
    violation: Tensor  # [B] bool: live rows whose action is out of range or masked


class SampleParams(NamedTuple):
    """Constants of :func:`sample_episodes` (from the config)."""

    scen_cum: Tensor  # cumulative scenario probabilities
    scen_code: Tensor  # scenario codes (0 single, 1 bidirectional) in config order
    act_lo: Tensor  # [A] acceleration lower bound per ego action
    act_hi: Tensor  # [A] acceleration upper bound per ego action
    act_jl: Tensor  # [A] largest acceleration change per step per ego action
    n_min: int
    n_max: int
    lane_width: float
    length: float
    goal_distance: float
    ego_d_min: float
    ego_d_max: float
    other_d_min: float
    other_d_max: float
    spawn_gap: float
    speed_min: float
    speed_max: float
    ood_speed: float  # <= 0: no OOD speed
    stop_probability: float
    top_probability: float
    ego_speed: float
    ego_v0: float
    ring: float
    other_max_decel: float
    amax: float
    delta: float


class Scenario(NamedTuple):
    """Descriptive per-episode tensors drawn by :func:`sample_episodes` (not needed to step)."""

    scenario: Tensor  # [B] int64 code
    n: Tensor  # [B] number of vehicles
    pos: Tensor  # [B, V] start positions
    vel: Tensor  # [B, V] start speeds
    from_top: Tensor  # [B, N] bool
    stop: Tensor  # [B, N] bool stopping vehicles
    desired: Tensor  # [B, N] desired speeds
    sp_give: Tensor  # [B, 1] ego pos of the give-way stop point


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


def action_params(
    action: Tensor, live: Tensor, wait: Tensor, ep: EpisodeParams, stop_duration: float
) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Per-decision parameters of every column: the ego's from its action, the others' from the episode.

    Returns ``(thr, alt_c, cpen, sp0, lo, hi, jl, lead, violation)``: ``[B, V]`` each (``lead``
    int64 leader columns), ``violation`` ``[B]`` bool (live rows with an out-of-range or masked action).
    A stopping vehicle's stop line is dropped (``sp0 = -inf``) once it has stood there ``stop_duration``.
    """
    B = action.shape[0]
    a_c = action.clamp(0, 6)
    violation = ((action != a_c) | ~ep.legal.gather(1, a_c.unsqueeze(1)).squeeze(1)) & live.squeeze(1)
    row = ep.ego_tab.gather(1, a_c.view(B, 1, 1).expand(B, 1, ep.ego_tab.shape[2])).transpose(1, 2)
    prm = torch.cat([row, ep.prm_o], 2)
    thr, alt_c, cpen, sp0, lo, hi, jl = prm.unbind(1)
    lead = torch.cat([ep.ego_lead_tab.gather(1, a_c.unsqueeze(1)), ep.lead_o], 1)
    sp0 = torch.where(wait < stop_duration, sp0, torch.full_like(sp0, -float("inf")))
    return thr, alt_c, cpen, sp0, lo, hi, jl, lead, violation


def power(x: Tensor, exponent: float) -> Tensor:
    """``x ** exponent`` computed alike for every element whatever the batch size: an integral exponent
    (1…16, the IDM's δ = 4) by repeated squaring, multiplications only. ``torch.pow`` runs a vectorised
    kernel on tensors of 32 elements or more and a scalar one on smaller tensors (and on the tail), and
    the two differ in the last bit for some inputs, so a row's trajectory would depend on how many rows
    are stepped with it (a population's seed would not be its single run bit for bit). Other exponents
    fall back to ``torch.pow``."""
    n = int(exponent)
    if float(n) != exponent or n < 1 or n > 16:
        return x.pow(exponent)
    result = x
    n -= 1
    base = x
    while n > 0:  # result = x * x^(n-1), the remaining power by squaring
        if n % 2 == 1:
            result = result * base
        n = n // 2
        if n > 0:
            base = base * base
    return result


def idm_acceleration(
    p: Tensor,
    v: Tensor,
    lead: Tensor,
    thr: Tensor,
    alt_c: Tensor,
    cpen: Tensor,
    sp0: Tensor,
    inv_v0: Tensor,
    col_m: Tensor,
    col_tb: Tensor,
    col_t: Tensor,
    passed_t: Tensor,
    amax: float,
    delta: float,
    s0s: float,
    k_s: float,
) -> Tensor:
    """IDM acceleration ``[B, V]`` towards the nearer of the moving leader and the standing obstacle.

    ``col_*`` as in :class:`StepConstants`; ``passed_t`` ``[B, V]`` the gap used for a standing
    obstacle already passed (``col_passed`` expanded once per decision); ``s0s`` = s0·√a_max and ``k_s`` = k_dv·√a_max (a_max folded in:
    a = a_max − (v a_max^(1/δ)/v0)^δ − (√a_max s*/s)²).
    """
    # moving leader: gap to the vehicle ahead (ring) or to the projected car j (ego)
    raw = p - p.gather(1, lead)
    lv = v.gather(1, lead)
    alt = torch.addcmul(torch.addcmul(alt_c, raw, col_m), col_tb, v)
    gd = (torch.where(raw < thr, alt, raw) + cpen).clamp_min(1e-3)
    # standing obstacle (intersection start for give way / fallback, stop line), if ahead
    gs = p - sp0
    gs = torch.where(gs > 0, gs, passed_t)
    to_obstacle = gs < gd
    gap = torch.where(to_obstacle, gs, gd)
    dv = torch.where(to_obstacle, v, v - lv)
    ss = (v * torch.add(col_t, dv, alpha=k_s)).clamp_min(0.0) + s0s
    return (amax - power(v * inv_v0, delta)) - (ss / gap).square()


def events(
    P: Tensor, ep: EpisodeParams, c: StepConstants, live: Tensor, n_sub: int, n_sub_B: Optional[Tensor]
) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
    """Collision and goal over the decision's steps; the first event ends the episode.

    ``P`` ``[B, S+1, V]`` positions (index 0 = before the step). Returns ``(coll, goal, before, k)``:
    ``[B, 1]`` bool collision / goal, ``before`` ``[B, S]`` bool steps before the event (those that
    count), ``k`` ``[B, 1]`` int64 history index of the state to keep (0 for rows already done).
    """
    Pn = P[:, 1:]
    pe = Pn[:, :, :1]
    coll_BS = (((pe + ep.xl.unsqueeze(1)).abs() < c.r_coll) & (Pn[:, :, 1:].abs() < c.r_coll)).any(2)
    ev = coll_BS | (Pn[:, :, 0] <= ep.goal_pos)
    if n_sub_B is not None:  # rows with fewer steps (seed groups at different phases) ignore the extra ones
        valid = torch.arange(n_sub, device=P.device).unsqueeze(0) < n_sub_B.unsqueeze(1)
        ev = ev & valid
        before = (ev.cumsum(1) == 0) & valid
    else:
        before = ev.cumsum(1) == 0
    cum = ev.cumsum(1)
    coll = (coll_BS & ev & (cum == 1)).any(1, keepdim=True) & live
    ended = ev.any(1, keepdim=True) & live
    goal = ended & ~coll
    if n_sub_B is None:
        k = ((before.sum(1, keepdim=True) + 1).clamp_max(n_sub)) * live
    else:
        k = torch.minimum(before.sum(1, keepdim=True) + 1, n_sub_B.unsqueeze(1)) * live
    return coll, goal, before, k


def reward_of(coll: Tensor, goal: Tensor, da_ego: Tensor, before: Tensor, live: Tensor, pen_coef: float) -> Tensor:
    """+1 goal, −1 collision, minus ``pen_coef·Σ Δa²`` over the counted steps (``da_ego`` ``[B, S]``); 0 if done."""
    jerk_pen = (da_ego.square() * before).sum(1, keepdim=True) * pen_coef
    return torch.where(live, (goal.to(da_ego.dtype) - coll.to(da_ego.dtype)) - jerk_pen, torch.zeros_like(jerk_pen))


def decision_step(
    state: State,
    action: Tensor,
    ep: EpisodeParams,
    c: StepConstants,
    n_sub: int,
    n_sub_B: Optional[Tensor] = None,
) -> Tuple[List[Tensor], Tensor, Tensor, Tensor, Tensor]:
    """Simulate one decision (``n_sub`` simulation steps of ``c.dt``) for every row.

    Shapes: ``B`` rows, ``V = 5`` columns, ``N = 4`` slots, ``A = 7`` actions, ``F = 7`` params.
    ``action`` ``[B]`` int64 decisions (0..6). Rows already done are not simulated (state returned
    unchanged, reward 0). ``n_sub_B`` ``[B]`` (optional): per-row step counts ``<= n_sub`` (seed
    groups at different phases of the schedule).

    Returns the fields of a :class:`StepResult`, as a plain tuple ``(state fields in State order
    (a list), reward, done, observation, violation)``: a NamedTuple returned by TorchScript builds a
    new Python class on every call (slow); ``StepResult(State(*r[0]), *r[1:])`` names them.
    """
    B = state.pos.shape[0]
    V = state.pos.shape[1]
    live = ~(state.terminated | state.truncated)
    thr, alt_c, cpen, sp0, lo, hi, jl, lead, violation = action_params(action, live, state.wait, ep, c.stop_duration)
    njl = -jl
    half_dt = 0.5 * c.dt
    sq_a = c.amax**0.5
    s0s = c.s0 * sq_a
    k_s = c.k_dv * sq_a

    pos_l: List[Tensor] = [state.pos]
    vel_l: List[Tensor] = [state.vel]
    acc_l: List[Tensor] = [state.acc]
    da_l: List[Tensor] = []
    p, v, a = state.pos, state.vel, state.acc
    inv_v0, col_m, col_tb, col_t, amax, delta, dt = ep.inv_v0, c.col_m, c.col_tb, c.col_t, c.amax, c.delta, c.dt
    passed_t = c.col_passed.expand(B, V)
    zero_t = torch.zeros_like(p)
    for _ in range(n_sub):
        a_idm = idm_acceleration(p, v, lead, thr, alt_c, cpen, sp0, inv_v0, col_m, col_tb, col_t, passed_t, amax, delta, s0s, k_s)
        # acceleration and jerk limits (only the ego has finite jerk limits), relative to the
        # acceleration realised at the previous step
        da = (torch.clamp(a_idm, lo, hi) - a).clamp(njl, jl)
        a_cmd = a + da
        v_raw = torch.add(v, a_cmd, alpha=dt)
        v_new = v_raw.clamp_min(0.0)
        # a vehicle that comes to / stays at rest realises no negative acceleration: its acceleration
        # is 0 (a braking command holds it), and the step's change is not charged as jerk
        a = torch.where(v_raw > 0.0, a_cmd, zero_t)
        p = torch.sub(p, v + v_new, alpha=half_dt)
        v = v_new
        pos_l.append(p)
        vel_l.append(v)
        acc_l.append(a)
        da_l.append(da)

    P = torch.stack(pos_l, 1)  # [B, S+1, V]; index 0 = state before the step
    coll, goal, before, k = events(P, ep, c, live, n_sub, n_sub_B)
    Vh = torch.stack(vel_l, 1)
    # steps that end at rest (speed 0) are not charged: that is where the step's speed was clamped
    moving = Vh[:, 1:, 0] > 0.0
    reward = reward_of(coll, goal, torch.stack(da_l, 1)[:, :, 0], before & moving, live, c.pen_coef)
    H = torch.cat([P, Vh, torch.stack(acc_l, 1)], 2)
    Hk = H.gather(1, k.unsqueeze(2).expand(B, 1, 3 * V)).squeeze(1)
    pos_f, vel_f, acc_f = Hk.split(V, 1)
    vel_f = vel_f.contiguous()  # contiguous state (stable strides: no torch.compile recompiles)
    acc_f = acc_f.contiguous()
    # stopping vehicles count the time they stand at their stop line (once per decision)
    gsf = pos_f - sp0
    standing = (gsf > 0) & (gsf < c.near_stop) & (vel_f < 0.05)
    if n_sub_B is None:
        wait_f = torch.where(standing, state.wait + ep.wait_dt * (float(n_sub) * c.dt), state.wait)
    else:  # the same float32 value per row as float(n_sub) * dt
        t_dec = (n_sub_B.to(torch.float64) * c.dt).to(state.pos.dtype).unsqueeze(1)
        wait_f = torch.where(standing, state.wait + ep.wait_dt * t_dec, state.wait)
    # re-entry at the start of the road (constant flow)
    wrapped = pos_f < c.col_wrap
    pos_f = torch.where(wrapped, pos_f + c.ring, pos_f)
    wait_f = torch.where(wrapped, torch.zeros_like(wait_f), wait_f)

    sim_new = state.sim_steps + k.squeeze(1)
    ended = coll | goal
    term_new = state.terminated | ended
    trunc_new = state.truncated | (live & ~ended & (sim_new.unsqueeze(1) >= c.max_steps))
    obs = build_observation(pos_f, vel_f, acc_f, ep.xl, ep.active, ep.goal_pos, c.half_extent, c.ego_scale, c.slot_scale)
    new = [pos_f, vel_f, acc_f, wait_f, state.collision | coll, state.goal_reached | goal, term_new, trunc_new, sim_new]
    return new, reward, term_new | trunc_new, obs, violation


def sample_episodes(U: Tensor, p: SampleParams) -> Tuple[List[Tensor], List[Tensor]]:
    """Draw new episodes from uniforms ``U`` ``[B, 19]`` (all 19 columns always used, in order).

    Column use: 0 scenario, 1 number of vehicles N, 2 ego start distance, 3..6 slot start
    positions, 7..10 desired speeds, 11..14 stop intentions, 15..18 lanes (bidirectional only).
    ``p.ood_speed <= 0`` means no OOD speed; otherwise it replaces every drawn desired speed (the
    draws are the same, so a seed gives the same scenarios with only the speeds changed).

    Slots 0..N-1 (observation slots 1..N) are the vehicles in generation order. On each lane the
    start positions are uniform over the configurations in [other_d_min, other_d_max] whose
    centres are at least ``spawn_gap`` apart (sorted-uniform trick), so vehicles never spawn
    overlapping and a slot's position does not depend on its index.

    Returns ``(episode, scenario)``: the fields of :class:`EpisodeParams` and of :class:`Scenario`,
    in order, as lists (see :func:`decision_step` on NamedTuples returned by TorchScript).
    """
    NV = 4
    inf = float("inf")
    sidx = (U[:, 0:1] >= p.scen_cum[:-1].unsqueeze(0)).sum(1)
    scenario = p.scen_code[sidx]
    is_bi = (scenario == 1).unsqueeze(1)
    n = (p.n_min + (U[:, 1] * float(p.n_max - p.n_min + 1)).floor().to(torch.int64)).clamp(p.n_min, p.n_max)
    slot = torch.arange(NV, device=U.device).unsqueeze(0)
    active = slot < n.unsqueeze(1)
    half_w = 0.5 * p.lane_width
    ul = U[:, 15:19]
    from_top = torch.where(is_bi, ul < p.top_probability, torch.ones_like(active))
    x_lane = torch.where(from_top, torch.full_like(ul, -half_w), torch.full_like(ul, half_w))
    x_lane = torch.where(is_bi, x_lane, torch.zeros_like(ul))
    xl = torch.where(active, x_lane, torch.full_like(ul, 1.0e4))  # FAR
    zero1 = torch.zeros_like(U[:, :1])
    x_first = torch.where(is_bi, zero1 - half_w, zero1)
    x_last = torch.where(is_bi, zero1 + half_w, zero1)
    pos_e = (p.ego_d_min + U[:, 2:3] * (p.ego_d_max - p.ego_d_min)) - x_first
    sp_give = 0.5 * p.length - (x_first - half_w)
    goal_pos = -(x_last + p.goal_distance)
    # spawn positions on each lane with a minimum gap
    u = U[:, 3:7]
    same = (from_top.unsqueeze(2) == from_top.unsqueeze(1)) & active.unsqueeze(2) & active.unsqueeze(1)
    rank = (same & (u.unsqueeze(1) < u.unsqueeze(2))).sum(2)
    n_lane = same.sum(2)
    span = ((p.other_d_max - p.other_d_min) - (n_lane - 1).clamp_min(0).to(u.dtype) * p.spawn_gap).clamp_min(0.0)
    pos_o = p.other_d_min + u * span + rank.to(u.dtype) * p.spawn_gap
    # leader = cyclic predecessor on the same lane (the order on a ring lane never changes)
    target = torch.remainder(rank - 1, n_lane.clamp_min(1))
    match = same & (rank.unsqueeze(1) == target.unsqueeze(2))
    lead_o = match.to(torch.int64).argmax(2) + 1
    has_lead = active & (n_lane > 1)
    desired = p.speed_min + U[:, 7:11] * (p.speed_max - p.speed_min)
    if p.ood_speed > 0:
        desired = torch.full_like(desired, p.ood_speed)
    stop = (U[:, 11:15] < p.stop_probability) & active
    half_ext = half_w + 0.5 * p.length
    full_o = torch.ones_like(u)
    prm_o = torch.stack(
        [
            torch.zeros_like(u),  # thr
            full_o * p.ring,  # alt_c
            torch.where(has_lead, full_o * -p.length, full_o * inf),  # cpen
            torch.where(stop, full_o * half_ext, full_o * -inf),  # sp0 (stop line)
            full_o * -p.other_max_decel,  # lo
            full_o * inf,  # hi
            full_o * inf,  # jl
        ],
        1,
    )
    # ego parameter table, one row per action: 0 take way, 1 give way, 2..5 follow car 1..4, 6 fallback
    A = p.act_lo.shape[0]
    B = U.shape[0]
    a_idx = torch.arange(A, device=U.device)
    is_follow = ((a_idx >= 2) & (a_idx <= 5)).unsqueeze(0)
    is_give = ((a_idx == 1) | (a_idx == 6)).unsqueeze(0)
    xl_a = torch.cat([zero1, zero1, xl, zero1], 1)  # [B, A]
    full_e = torch.ones(B, A, dtype=U.dtype, device=U.device)
    ego_tab = torch.stack(
        [
            torch.where(is_follow, -xl_a, 0.0 * full_e),  # thr
            torch.where(is_follow, p.length - xl_a, p.length * full_e),  # alt_c
            torch.where(is_follow, xl_a - p.length, inf * full_e),  # cpen
            torch.where(is_give, sp_give.expand(B, A), -inf * full_e),  # sp0 (start of the intersection)
            p.act_lo.unsqueeze(0).expand(B, A),
            p.act_hi.unsqueeze(0).expand(B, A),
            p.act_jl.unsqueeze(0).expand(B, A),
        ],
        2,
    )
    ego_lead_tab = torch.where(is_follow, a_idx.unsqueeze(0) - 1, torch.zeros_like(a_idx).unsqueeze(0)).expand(B, A)
    scale = p.amax ** (1.0 / p.delta)
    pos = torch.cat([pos_e, pos_o], 1)
    vel = torch.cat([zero1 + p.ego_speed, desired], 1)
    inv_v0 = torch.cat([zero1 + scale / p.ego_v0, scale / desired], 1)
    wait_dt = torch.cat([zero1, stop.to(U.dtype)], 1)
    legal = torch.cat([torch.ones_like(active[:, :2]), active, torch.ones_like(active[:, :1])], 1)
    episode = [ego_tab, ego_lead_tab.contiguous(), prm_o, lead_o, inv_v0, wait_dt, xl, active, goal_pos, legal]
    return episode, [scenario, n, pos, vel, from_top, stop, desired, sp_give]
