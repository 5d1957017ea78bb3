"""The intersection task's observation and action layout, in one place (envs/ and modules/ both import it;
it imports nothing of the project).

>>> OBS_DIM, N_ACTIONS, FALLBACK_ACTION
(27, 6, 6)
"""

#: number of vehicle slots in the observation (paper: four surrounding vehicles)
MAX_VEHICLES = 4
#: ego features (p_goal, v, a) and features per vehicle slot (p^s_e, p^c_e, p^s_o, p^c_o, v_o, a_o)
EGO_DIM, SLOT_DIM = 3, 6
#: observation size: 3 ego features + 4 slots x 6 features
OBS_DIM = EGO_DIM + SLOT_DIM * MAX_VEHICLES
#: number of learned (tactical) actions: take way, give way, follow car 1..4
N_ACTIONS = 6
#: the fallback a_safe (give way, no jerk limit, a_max = 10 m/s²), the action after the learned ones
FALLBACK_ACTION = N_ACTIONS

__all__ = ["EGO_DIM", "FALLBACK_ACTION", "MAX_VEHICLES", "N_ACTIONS", "OBS_DIM", "SLOT_DIM"]
