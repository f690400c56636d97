"""The info keys of a merge-ramp step: the contract between the env and the transforms.

A module of its own so that ``dsmop_torchrl.transforms`` reads it without importing the env (and
highway-env), and ``dsmop_torchrl.envs`` imports the transforms only inside ``make_merge_env``:
no import loop between the two subpackages.
"""
from __future__ import annotations

#: The info keys written on every ``step``/``reset``; types are Python float/bool/int.
INFO_KEYS = (
    "ego_x",  # longitudinal position x_t at the end of the decision step [m]
    "ego_x_prev",  # longitudinal position x_{t-1} at its start [m]
    "ego_vx",  # longitudinal velocity v_x of the ego [m/s]
    "dt",  # decision interval 1 / policy_frequency [s]
    "abs_accel",  # mean over simulation frames of |a| / a_max (realized, after clipping) in [0, 1]
    "abs_steering",  # mean over simulation frames of |delta| / delta_max in [0, 1]
    "neighbour_vx",  # mean v_x of the neighbours (see neighbour_mean_vx) [m/s]
    "n_neighbours",  # how many neighbours that mean is over
    "crashed",  # the ego is crashed
    "other_crashes",  # how many other vehicles became crashed during this step
    "in_zone",  # the ego was in a restricted zone when the action was chosen
    "invalid_action",  # the chosen action is prohibited in that zone
    "offroad",  # the ego left the road
    "is_success",  # merged: on a main-road lane past goal_x, not crashed, before the time limit
    "density",  # the traffic density rho of this episode
    "speed",  # ego speed [m/s]
)

__all__ = ["INFO_KEYS"]
