"""Eq. 11-14 of the paper and the [0, 1] utility: the one implementation, shared by the env's own
scalar reward and the TorchRL ``MultiObjectiveReward`` transform.

Every function works elementwise on Python floats, numpy arrays and torch tensors. The settings
(``w_steer``, ``lambda_c``, ``xi``, ``v_max``, ``flow_scale``, ``crash_penalty``) are checked by
:func:`check_settings`, which the env and the transform call before any step: a nan or inf weight
would otherwise turn every reward into nan.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real

import numpy as np

#: each scalar setting -> (lower bound, whether the bound itself is allowed)
_SCALAR_SETTINGS = {
    "w_steer": (0.0, True),
    "lambda_c": (0.0, True),
    "crash_penalty": (0.0, True),
    "v_max": (0.0, False),
    "flow_scale": (0.0, False),
}


def _finite_number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise TypeError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return float(value)


def check_settings(**settings) -> None:
    """Refuse bad reward settings, naming the field: any of ``w_steer``, ``lambda_c``,
    ``crash_penalty`` (finite, >= 0), ``v_max``, ``flow_scale`` (finite, > 0) and ``xi`` (3 finite
    weights >= 0 with a positive sum). Raises ``TypeError`` for a non-number, else ``ValueError``.

    Examples:
        >>> check_settings(w_steer=0.5, xi=(1.0, 1.0, 1.0))
        >>> check_settings(xi=(1.0, float("nan"), 1.0))
        Traceback (most recent call last):
        ...
        ValueError: xi[1] must be finite, got nan
    """
    for name, value in settings.items():
        if name == "xi":
            try:
                items = [] if isinstance(value, (str, bytes)) else list(value)
            except TypeError:
                items = []
            if len(items) != 3:
                raise ValueError(f"xi must be 3 weights (eff, flow, comf), got {value!r}")
            weights = [_finite_number(f"xi[{i}]", v) for i, v in enumerate(items)]
            if min(weights) < 0 or sum(weights) <= 0:
                raise ValueError(f"xi must be 3 non-negative weights with a positive sum, got {tuple(items)!r}")
            continue
        if name not in _SCALAR_SETTINGS:
            raise TypeError(f"unknown reward setting {name!r}; valid: {sorted([*_SCALAR_SETTINGS, 'xi'])}")
        number = _finite_number(name, value)
        low, inclusive = _SCALAR_SETTINGS[name]
        if number < low or (number == low and not inclusive):
            raise ValueError(f"{name} must be {'>=' if inclusive else '>'} {low:g}, got {value!r}")


def _clip01(x):
    return x.clamp(0.0, 1.0) if hasattr(x, "clamp") else np.clip(x, 0.0, 1.0)


def efficiency(x, x_prev, dt):
    """Eq. 11: r_eff = (x_t - x_{t-1}) / dt, the ego's longitudinal progress rate [m/s]."""
    return (x - x_prev) / dt


def flow(ego_vx, neighbour_vx):
    """Eq. 12: r_flow = -|v_x^ego - mean v_x^neigh| [m/s]."""
    return -abs(ego_vx - neighbour_vx)


def comfort(abs_accel, abs_steering, w_steer):
    """Eq. 13: r_comf = -(|a_t| + w_steer |delta_t|), a and delta normalized to [-1, 1]."""
    return -(abs_accel + w_steer * abs_steering)


def objectives(x, x_prev, dt, ego_vx, neighbour_vx, abs_accel, abs_steering, w_steer):
    """(r_eff, r_flow, r_comf) of Eq. 11-13."""
    return (
        efficiency(x, x_prev, dt),
        flow(ego_vx, neighbour_vx),
        comfort(abs_accel, abs_steering, w_steer),
    )


def safety_cost(ego_crashed, other_crashes, invalid_in_zone, lambda_c):
    """Eq. 14: C_total = I(c_ego) + sum_i I(c_i) + lambda_c I(s_t in S_zone and a_t = a_invalid).

    ``other_crashes`` counts the other vehicles that became crashed during the step (a crash of two
    social vehicles counts 2, an ego-vehicle collision counts 1 for the ego and 1 for the other).
    """
    return ego_crashed * 1.0 + other_crashes * 1.0 + lambda_c * (invalid_in_zone * 1.0)


def normalized_objectives(r_eff, r_flow, r_comf, v_max, flow_scale, w_steer):
    """Map each raw objective to [0, 1], 1 best.

    eff: r_eff / v_max clipped (progress at v_max m/s or more is 1, standing still or reversing 0);
    flow: 1 - |dv| / flow_scale clipped (a speed mismatch of flow_scale m/s or more is 0);
    comf: 1 + r_comf / (1 + w_steer) (r_comf lies in [-(1 + w_steer), 0]).
    """
    return (
        _clip01(r_eff / v_max),
        1.0 - _clip01(-r_flow / flow_scale),
        1.0 - _clip01(-r_comf / (1.0 + w_steer)),
    )


def utility(objs, xi: Sequence[float], v_max: float, flow_scale: float, w_steer: float):
    """The scalar utility in [0, 1]: sum_i xi_i n_i / sum_i xi_i over the normalized objectives.

    ``objs`` has the three raw objectives (eff, flow, comf) in its last dimension.
    """
    n_eff, n_flow, n_comf = normalized_objectives(
        objs[..., 0], objs[..., 1], objs[..., 2], v_max, flow_scale, w_steer
    )
    xi0, xi1, xi2 = (float(v) for v in xi)
    total = xi0 + xi1 + xi2
    if not total > 0 or not math.isfinite(total):
        raise ValueError(f"xi weights must be finite with a positive sum, got {tuple(xi)!r}")
    return (xi0 * n_eff + xi1 * n_flow + xi2 * n_comf) / total
