"""Which vehicle classes the fast path reproduces.

The fast vehicle path applies to stock ``IDMVehicle``, ``ControlledVehicle``/``MDPVehicle`` and plain
``Vehicle``, and to subclasses that override none of the methods involved; ``_vehicle_kind`` decides
(cached per class).
"""
from __future__ import annotations

from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

_IDM, _CONTROLLED, _PLAIN, _UNKNOWN = 0, 1, 2, 3
_COMMON = ("step", "clip_actions", "on_state_update", "velocity", "direction", "lane_distance_to")
_IDM_METHODS = _COMMON + (
    "act", "follow_road", "change_lane_policy", "mobil", "acceleration", "desired_gap",
    "steering_control",
)
_CONTROLLED_METHODS = _COMMON + ("follow_road", "steering_control", "speed_control")
_kind_cache: dict[type, int] = {}


def _same_methods(cls: type, base: type, names: tuple[str, ...]) -> bool:
    return all(getattr(cls, name, None) is getattr(base, name) for name in names)


def _vehicle_kind(cls: type) -> int:
    kind = _kind_cache.get(cls)
    if kind is None:
        if issubclass(cls, IDMVehicle) and _same_methods(cls, IDMVehicle, _IDM_METHODS):
            kind = _IDM
        elif (
            issubclass(cls, ControlledVehicle)
            and cls.act in (ControlledVehicle.act, MDPVehicle.act)
            and _same_methods(cls, ControlledVehicle, _CONTROLLED_METHODS)
        ):
            kind = _CONTROLLED
        elif issubclass(cls, Vehicle) and cls.act is Vehicle.act and _same_methods(cls, Vehicle, _COMMON):
            kind = _PLAIN
        else:
            kind = _UNKNOWN
        _kind_cache[cls] = kind
    return kind


def _vehicle_kinds(vehicles: list) -> list:
    """``[_vehicle_kind(type(v)) for v in vehicles]``, from the cache when every class is in it."""
    kinds = [_kind_cache.get(cls) for cls in map(type, vehicles)]
    return [_vehicle_kind(type(v)) for v in vehicles] if None in kinds else kinds


def _stock_object_motion(obj) -> bool:
    """Whether ``obj.velocity``/``obj.direction`` are the stock ``speed * [cos h, sin h]``."""
    cls = type(obj)
    return getattr(cls, "velocity") in (RoadObject.velocity, Vehicle.velocity) and (
        getattr(cls, "direction") is RoadObject.direction
    )

