"""Configuration of the intersection simulator (Hoel, Tram, Sjöberg, ITSC 2020, Sect. III-A..III-D, Table I).

:class:`IntersectionConfig` is a plain dataclass usable as a Hydra/OmegaConf structured
config (only float/int/bool/str, ``Optional[float]`` and ``List[...]`` fields). Every number
given by the paper is the default; every choice the paper leaves open is a field with a
one-line comment. ``__post_init__`` validates the values (``OmegaConf.to_object`` runs it) and
raises :class:`ValueError` naming the field and the allowed range.

Geometry (all lengths in m, speeds in m/s): the ego drives left→right along the x axis (its
lane centre is y = 0, lane width ``lane_width``); the crossing road is vertical. ``single``:
one lane centred on x = 0, traffic coming from the top. ``bidirectional``: two lanes, the
southbound one (from the top) centred on x = -lane_width/2 and the northbound one (from the
bottom) on x = +lane_width/2. A *crossing point* is where the ego lane's centre line meets a
crossing lane's centre line.

Examples:
    >>> cfg = IntersectionConfig()
    >>> cfg.sim_dt, cfg.max_time, cfg.n_vehicles_max
    (0.04, 20.0, 4)
    >>> IntersectionConfig(stop_probability=1.5)
    Traceback (most recent call last):
    ...
    ValueError: env.stop_probability=1.5 is outside [0, 1]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import List, Optional

__all__ = ["IntersectionConfig", "SCENARIOS", "MAX_VEHICLES"]

#: scenario names understood by the simulator (paper Fig. 3)
SCENARIOS = ("single", "bidirectional")
from rpf_torchrl.layout import MAX_VEHICLES  # noqa: E402  (number of vehicle slots; the layout, one place)


@dataclass
class IntersectionConfig:
    """Parameters of :class:`~rpf_torchrl.envs.IntersectionEnv` (paper numbers are the defaults)."""

    # ---- time (paper Sect. III-A, III-B) -------------------------------------------------
    sim_dt: float = 0.04  # paper: simulation at 25 Hz (Δτ = 0.04 s)
    # paper: decisions at 4 Hz = 6.25 sim steps; our choice: a fixed repeating pattern (4 decisions = 25 steps = 1 s)
    substep_schedule: List[int] = field(default_factory=lambda: [6, 6, 6, 7])
    max_time: float = 20.0  # paper: timeout τ_max = 20 s (→ truncated, not terminated)

    # ---- scenario (paper Sect. III-A, Fig. 3) ----------------------------------------------
    scenarios: List[str] = field(default_factory=lambda: ["single", "bidirectional"])  # paper: both layouts
    scenario_weights: List[float] = field(default_factory=lambda: [1.0, 1.0])  # our choice: equally likely
    lane_width: float = 3.5  # our choice: lane width of every lane
    vehicle_length: float = 4.5  # our choice: length of every vehicle (ego included)
    vehicle_width: float = 1.8  # our choice: width of every vehicle (ego included)
    goal_distance: float = 10.0  # paper: goal 10 m past the last crossing point (ego centre)
    # our choice: crossing road spans [-road_after, +road_before] m around the crossing point; a vehicle
    # leaving it re-enters at the start (car following treats the road as a ring of that length)
    road_before: float = 60.0
    road_after: float = 40.0

    # ---- ego (paper Table I, Sect. III-B) --------------------------------------------------
    ego_start_distance_min: float = 50.0  # paper: ego centre 50–60 m before the (first) crossing point
    ego_start_distance_max: float = 60.0
    ego_start_speed: float = 10.0  # paper: 10 m/s
    ego_desired_speed: float = 15.0  # our choice: IDM desired speed of the ego
    ego_time_gap: float = 1.0  # our choice: IDM time gap of the ego (same as the others')
    ego_max_jerk: float = 5.0  # paper: j_max = 5 m/s³
    ego_max_accel: float = 5.0  # paper: a_max = 5 m/s²
    ego_max_decel: float = 5.0  # our choice: braking limited like acceleration, |a| ≤ 5 m/s²
    fallback_max_accel: float = 10.0  # paper: a_safe = give way, a_max = 10 m/s², no jerk limit
    fallback_max_decel: float = 10.0  # our choice: the fallback's braking limit equals its a_max
    follow_behind_time_gap: float = 0.5  # paper: 'follow car j' target when car j is behind the ego (0.5 s)
    # our choice (paper silent): once the ego's front has passed the stop point (the start of the
    # intersection), give way and the fallback drive on like take way ('drive_on'), or brake to a stop
    # where the ego is, inside the intersection ('brake'); README, Assumptions, has the evidence
    give_way_past_stop: str = "drive_on"

    # ---- other vehicles (paper Table I) ----------------------------------------------------
    n_vehicles_min: int = 1  # paper: N ∈ {1,2,3,4}, uniform (n_vehicles_min=0 gives empty roads, for tests)
    n_vehicles_max: int = 4
    other_start_distance_min: float = 10.0  # paper: 10–55 m before the crossing point (vehicle centre)
    other_start_distance_max: float = 55.0
    other_speed_min: float = 8.0  # paper: desired speed 8–12 m/s
    other_speed_max: float = 12.0
    other_time_gap: float = 1.0  # paper: IDM time gap 1 s
    stop_probability: float = 0.25  # paper: 1/4 of the vehicles stop at the intersection
    stop_duration: float = 5.0  # our choice: a stopping vehicle waits this long (s) at the stop line, then drives on
    min_spawn_gap: float = 10.0  # our choice: minimum centre distance between spawned vehicles on the same lane
    top_probability: float = 0.5  # our choice: chance a vehicle comes from the top in the bidirectional scenario
    other_max_decel: float = 9.0  # our choice: braking limit of the other vehicles' IDM (m/s²)
    # paper (Sect. IV-B): out of distribution, every other vehicle's desired speed is this value (10–20 m/s)
    ood_speed: Optional[float] = None

    # ---- IDM (Treiber 2000), shared by all vehicles; the paper does not list them -------------
    idm_accel: float = 2.0  # our choice: IDM maximum acceleration a (m/s²)
    idm_decel: float = 3.0  # our choice: IDM comfortable deceleration b (m/s²)
    idm_min_gap: float = 2.0  # our choice: IDM jam distance s0 (m)
    idm_delta: float = 4.0  # our choice: IDM acceleration exponent δ

    # ---- observation scales (paper: inputs normalised to [-1, 1]; values are clamped) --------
    obs_distance_scale: float = 80.0  # our choice: distances divided by 80 m
    obs_speed_scale: float = 20.0  # our choice: speeds divided by 20 m/s
    obs_accel_scale: float = 10.0  # our choice: accelerations divided by 10 m/s²

    # ---- implementation -----------------------------------------------------------------
    backend: str = "jit"  # our choice: dynamics run as 'eager', 'jit' (TorchScript) or 'compile' (torch.compile)
    check_actions: bool = True  # raise on out-of-range/masked actions (one host sync per step)

    def __post_init__(self) -> None:  # noqa: C901 - a flat list of checks reads best
        def fail(name: str, msg: str) -> None:
            raise ValueError(f"env.{name}={getattr(self, name)!r} {msg}")

        def positive(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                fail(name, "must be a finite number > 0")

        def nonneg(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                fail(name, "must be a finite number >= 0")

        def prob(name: str) -> None:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                fail(name, "is outside [0, 1]")

        def ordered(lo: str, hi: str) -> None:
            if getattr(self, lo) > getattr(self, hi):
                raise ValueError(
                    f"env.{lo}={getattr(self, lo)!r} > env.{hi}={getattr(self, hi)!r}: empty range, "
                    f"need {lo} <= {hi}"
                )

        for name in (
            "sim_dt", "max_time", "lane_width", "vehicle_length", "vehicle_width", "road_before",
            "road_after", "ego_desired_speed", "ego_time_gap", "ego_max_jerk", "ego_max_accel",
            "ego_max_decel", "fallback_max_accel", "fallback_max_decel", "other_time_gap",
            "stop_duration", "min_spawn_gap", "other_max_decel", "idm_accel", "idm_decel",
            "idm_delta", "obs_distance_scale", "obs_speed_scale", "obs_accel_scale",
        ):
            positive(name)
        for name in (
            "goal_distance", "ego_start_distance_min", "ego_start_distance_max", "ego_start_speed",
            "follow_behind_time_gap", "other_start_distance_min", "other_start_distance_max",
            "other_speed_min", "other_speed_max", "idm_min_gap",
        ):
            nonneg(name)
        prob("stop_probability")
        prob("top_probability")
        ordered("ego_start_distance_min", "ego_start_distance_max")
        ordered("other_start_distance_min", "other_start_distance_max")
        ordered("other_speed_min", "other_speed_max")
        ordered("n_vehicles_min", "n_vehicles_max")
        if not (isinstance(self.n_vehicles_min, int) and 0 <= self.n_vehicles_min <= MAX_VEHICLES):
            fail("n_vehicles_min", f"is outside [0, {MAX_VEHICLES}] (integer)")
        if not (isinstance(self.n_vehicles_max, int) and 0 <= self.n_vehicles_max <= MAX_VEHICLES):
            fail("n_vehicles_max", f"is outside [0, {MAX_VEHICLES}] (integer)")
        sched = list(self.substep_schedule)
        if len(sched) == 0 or any((not isinstance(s, int)) or s < 1 for s in sched):
            fail("substep_schedule", "must be a non-empty list of integers >= 1")
        steps = self.max_time / self.sim_dt
        if abs(steps - round(steps)) > 1e-6:
            fail("max_time", f"must be a multiple of sim_dt={self.sim_dt}")
        names = list(self.scenarios)
        if len(names) == 0:
            fail("scenarios", f"must be a non-empty list of names from {list(SCENARIOS)}")
        for n in names:
            if n not in SCENARIOS:
                raise ValueError(f"env.scenarios contains unknown scenario {n!r}; allowed: {list(SCENARIOS)}")
        if len(set(names)) != len(names):
            fail("scenarios", "must not repeat a name")
        weights = list(self.scenario_weights)
        if len(weights) != len(names):
            raise ValueError(
                f"env.scenario_weights={weights!r} must have one weight per scenario ({len(names)}: {names})"
            )
        if any((not math.isfinite(w)) or w < 0 for w in weights) or sum(weights) <= 0:
            fail("scenario_weights", "must be finite, >= 0 and sum to a positive number")
        if self.road_before < self.other_start_distance_max:
            raise ValueError(
                f"env.road_before={self.road_before!r} must be >= env.other_start_distance_max="
                f"{self.other_start_distance_max!r} (vehicles spawn on the road)"
            )
        span = self.other_start_distance_max - self.other_start_distance_min
        if (self.n_vehicles_max - 1) * self.min_spawn_gap > span + 1e-9:
            fail(
                "min_spawn_gap",
                f"is too large: (n_vehicles_max-1)*min_spawn_gap must be <= {span} "
                "(the spawn range other_start_distance_max-min)",
            )
        if self.min_spawn_gap < self.vehicle_length:
            fail("min_spawn_gap", f"must be >= vehicle_length={self.vehicle_length}")
        if self.road_before + self.road_after < self.n_vehicles_max * self.min_spawn_gap:
            fail("road_after", "is too small: road_before+road_after must hold n_vehicles_max*min_spawn_gap")
        if self.ood_speed is not None and not (math.isfinite(self.ood_speed) and self.ood_speed > 0):
            fail("ood_speed", "must be None or a finite speed > 0 (m/s)")
        if self.give_way_past_stop not in ("drive_on", "brake"):
            fail("give_way_past_stop", "must be one of ['drive_on', 'brake']")
        if self.backend not in ("eager", "jit", "compile"):
            fail("backend", "must be one of ['eager', 'jit', 'compile']")

    # ------------------------------------------------------------------------------------
    @property
    def max_sim_steps(self) -> int:
        """Simulation steps before the timeout (500 by default)."""
        return int(round(self.max_time / self.sim_dt))
