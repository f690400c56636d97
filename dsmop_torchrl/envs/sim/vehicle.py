"""highway-env's vehicle model as array kernels over slots: IDM, MOBIL, the controllers, the step.

Each function is one stock method's arithmetic (named in its docstring), in the stock operation
order, elementwise over 1-D slot arrays (``numerics`` says why that rounds like the stock scalar
code).  Behaviour constants (``DELTA``, ``KP_A``, ...) are scalars or per-slot arrays, so a caller
may pass class constants (the batched simulator) or each vehicle's own (``FastRoad``, which honours
``randomize_behavior``).  The callers gather the slots (which vehicle, which neighbour, which lane);
the kernels only compute.
"""
from __future__ import annotations

import numpy as np

from dsmop_torchrl.envs.sim.lanes import LaneTable
from dsmop_torchrl.envs.sim.numerics import (
    HALF,
    NOT_ZERO_EPS,
    ONE,
    QUARTER_PI,
    TWO,
    ZERO,
    not_zero,
    rowwise_dot,
    wrap_to_pi,
)

_MINUS_ONE, _MINUS_QUARTER_PI = -ONE, -QUARTER_PI


def desired_speed(target_speed, speed_floor, speed_limit) -> np.ndarray:
    """``IDMVehicle.acceleration``'s target: ``np.clip(target_speed, 0, speed_limit)`` where the ego's
    lane has a limit; floor and limit -inf and inf where it has none (``LaneTable.speed_floor_row`` and
    ``speed_limit_row``: the max and min with infinities leave the target as it is, exactly)."""
    return np.minimum(np.maximum(target_speed, speed_floor), speed_limit)


def desired_gap(speed, rel_velocity, direction, d0, time_wanted, acc_max, acc_min) -> np.ndarray:
    """``IDMVehicle.desired_gap(ego, front)`` (projected): ``rel_velocity`` is ``ego.velocity -
    front.velocity`` and ``direction`` ``ego.direction``, (k, 2) arrays."""
    ab = -acc_max * acc_min
    dv = rowwise_dot(rel_velocity, direction)
    return d0 + speed * time_wanted + speed * dv / (TWO * np.sqrt(ab))


def idm_acceleration(speed, target_speed, speed_floor, speed_limit, distance, rel_velocity, direction, has_front,
                     is_vehicle, acc_max, acc_min, delta, d0, time_wanted) -> np.ndarray:
    """``IDMVehicle.acceleration(ego_vehicle, front_vehicle)``: per slot the ego's speed, target speed
    and the bounds of its lane's speed limit (see ``desired_speed``), ``distance`` = ``ego.lane_distance_to(front)``, the desired-gap
    inputs (see ``desired_gap``), whether there is a front vehicle (where not, ``distance`` and the
    velocities are ignored) and whether the ego is a ``Vehicle`` (else 0); the constants are those of
    the IDM vehicle that asks.  ``is_vehicle`` None: every ego is one."""
    target = np.maximum(np.abs(desired_speed(target_speed, speed_floor, speed_limit)), NOT_ZERO_EPS)  # |not_zero|
    acc = acc_max * (ONE - np.power(np.maximum(speed, ZERO) / target, delta))
    gap = desired_gap(speed, rel_velocity, direction, d0, time_wanted, acc_max, acc_min)
    acc = np.where(has_front, acc - acc_max * np.power(gap / not_zero(distance), 2), acc)
    return acc if is_vehicle is None else np.where(is_vehicle, acc, ZERO)


def mobil_accepts(new_following_a, new_following_pred_a, self_pred_a, self_a, old_following_a, old_following_pred_a,
                  politeness, min_acc_gain, max_braking_imposed, routed=None) -> np.ndarray:
    """``IDMVehicle.mobil(lane)`` from its six IDM accelerations (pure, so computing all six is the same
    as stock's early returns).  ``routed``: where the vehicle follows a route with a lane (then the
    lane change needs no gain, only a bearable own braking, and the caller also checks stock's
    route direction, which reads the current target lane)."""
    safe = ~(new_following_pred_a < -max_braking_imposed)
    jerk = self_pred_a - self_a + politeness * (
        new_following_pred_a - new_following_a + old_following_pred_a - old_following_a)
    gain = ~(jerk < min_acc_gain)
    if routed is None:
        return safe & gain
    return safe & np.where(routed, ~(self_pred_a < -max_braking_imposed), gain)


def idm_longitudinal(acc_own_lane, acc_target_lane, changing, acc_max) -> np.ndarray:
    """``IDMVehicle.act``'s acceleration: the IDM acceleration behind the front vehicle on the own lane,
    the smaller of that and the target lane's while changing lane, clipped to ``[-ACC_MAX, ACC_MAX]``."""
    acc = np.where(changing, np.minimum(acc_own_lane, acc_target_lane), acc_own_lane)
    return np.minimum(np.maximum(acc, -acc_max), acc_max)


def speed_control(target_speed, speed, kp_a) -> np.ndarray:
    """``ControlledVehicle.speed_control``."""
    return kp_a * (target_speed - speed)


def steering_control(lanes: LaneTable, rows, s, r, speed, heading, tau_pursuit, kp_lateral, kp_heading, length,
                     max_steering_angle) -> np.ndarray:
    """``ControlledVehicle.steering_control(target lane)``, clipped as ``act`` clips it: ``rows`` the
    target lanes' rows, ``s``/``r`` the vehicles' coordinates on them."""
    nz_speed = not_zero(speed)
    lane_next = s + speed * tau_pursuit
    future_heading = lanes.heading_at(rows, lane_next)
    lateral_speed_command = -kp_lateral * r
    heading_command = np.arcsin(np.minimum(np.maximum(lateral_speed_command / nz_speed, _MINUS_ONE), ONE))
    heading_ref = future_heading + np.minimum(np.maximum(heading_command, _MINUS_QUARTER_PI), QUARTER_PI)
    heading_rate_command = kp_heading * wrap_to_pi(heading_ref - heading)
    slip_angle = np.arcsin(np.minimum(np.maximum(length / TWO / nz_speed * heading_rate_command, _MINUS_ONE), ONE))
    steering = np.arctan(TWO * np.tan(slip_angle))
    return np.minimum(np.maximum(steering, -max_steering_angle), max_steering_angle)


def clip_actions(steering, acceleration, speed, crashed, max_speed, min_speed) -> tuple[np.ndarray, np.ndarray]:
    """``Vehicle.clip_actions``: (steering, acceleration) as the step applies them."""
    if np.count_nonzero(crashed):  # (count_nonzero: a fraction of .any()'s call overhead)
        steering = np.where(crashed, ZERO, steering)
        acceleration = np.where(crashed, _MINUS_ONE * speed, acceleration)
    over, under = speed > max_speed, speed < min_speed
    if np.count_nonzero(over):
        acceleration = np.where(over, np.minimum(acceleration, ONE * (max_speed - speed)), acceleration)
    if np.count_nonzero(under):  # (stock's elif: no speed is both over and under)
        acceleration = np.where(under & ~over, np.maximum(acceleration, ONE * (min_speed - speed)), acceleration)
    return steering, acceleration


def vehicle_step(x, y, heading, speed, steering, acceleration, length, dt: float, hit=None, impact_x=None,
                 impact_y=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``Vehicle.step`` after ``clip_actions`` (the kinematic bicycle model): new (x, y, heading,
    speed).  ``hit``: slots with a pending impact, displaced by ``(impact_x, impact_y)`` (the caller
    sets their crash flag and clears the impact)."""
    beta = np.arctan(HALF * np.tan(steering))
    course = heading + beta
    x = x + (speed * np.cos(course)) * dt
    y = y + (speed * np.sin(course)) * dt
    if hit is not None and np.count_nonzero(hit):
        x = np.where(hit, x + impact_x, x)
        y = np.where(hit, y + impact_y, y)
    new_heading = heading + speed * np.sin(beta) / (length / TWO) * dt
    return x, y, new_heading, speed + acceleration * dt
