"""Pandas-free drop-in replacement for highway-env's ``KinematicObservation``.

Stock ``KinematicObservation.observe()`` (highway-env 1.12.2) builds one dict per
observed object via ``to_dict`` and assembles them into a pandas DataFrame, which
costs a few milliseconds per call.  :class:`FastKinematicObservation` computes
exactly the same array directly from the vehicles' attributes with numpy.

Stock behaviours reproduced on purpose (they are quirks, not bugs of this module):

* the ego row always uses absolute coordinates, even when ``absolute=False``, and
  always observes its own intentions (``cos_d``/``sin_d``);
* obstacles (``RoadObject.to_dict``) have no ``heading``/``long_off``/``lat_off``/
  ``ang_off`` entries, so those cells are NaN; their ``vx``/``vy`` are 0 (minus the
  ego velocity in relative mode) and ``cos_d``/``sin_d`` are 0;
* the default ``features_range`` is computed at the first normalised call from the
  observer's road ``side_lanes`` and then cached in ``self.features_range``;
* normalisation/clipping happen before padding, so padding rows stay exactly 0;
* ``order="shuffled"`` shuffles ``obs[1:]`` (padding rows included) with
  ``env.np_random.shuffle``, consuming the RNG exactly as stock does;
* without a road the result is ``np.zeros(shape)`` (float64, as stock).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from highway_env.envs.common.observation import (
    KinematicObservation,
    observation_factory,
)
from highway_env.road.lane import AbstractLane
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from dsmop_torchrl.envs.geometry import ACCEL_LANE, RAMP_EDGES

__all__ = [
    "FAST_KINEMATICS",
    "MERGE_KINEMATICS",
    "MergeKinematicObservation",
    "KINEMATIC_FEATURES",
    "STOCK_OBSERVATION_TYPES",
    "FastKinematicObservation",
    "make_observation",
]

FAST_KINEMATICS = "FastKinematics"
MERGE_KINEMATICS = "MergeKinematics"

#: Features produced by ``Vehicle.to_dict`` (the only ones stock can select).
KINEMATIC_FEATURES: tuple[str, ...] = (
    "presence",
    "x",
    "y",
    "vx",
    "vy",
    "heading",
    "cos_h",
    "sin_h",
    "cos_d",
    "sin_d",
    "long_off",
    "lat_off",
    "ang_off",
)

#: Types accepted by ``highway_env.envs.common.observation.observation_factory``.
STOCK_OBSERVATION_TYPES: tuple[str, ...] = (
    "TimeToCollision",
    "Kinematics",
    "OccupancyGrid",
    "KinematicsGoal",
    "GrayscaleObservation",
    "AttributesObservation",
    "MultiAgentObservation",
    "TupleObservation",
    "DictObservation",
    "LidarObservation",
    "ExitObservation",
    "LaneLidarObservation",
    "NavigationObservation",
    "RelativeGoalObservation",
)

_ORDERS = ("sorted", "shuffled")
_KIND_VEHICLE, _KIND_OBJECT, _KIND_CUSTOM = 0, 1, 2


def _kind(obj: Any) -> int:
    """Which ``to_dict`` implementation stock would use for ``obj``."""
    to_dict = getattr(type(obj), "to_dict", None)
    if to_dict is Vehicle.to_dict:
        return _KIND_VEHICLE
    if to_dict is RoadObject.to_dict:
        return _KIND_OBJECT
    return _KIND_CUSTOM


class FastKinematicObservation(KinematicObservation):
    """``KinematicObservation`` without pandas; same arguments, same output."""

    def __init__(
        self,
        env,
        features: list[str] | None = None,
        vehicles_count: int = 5,
        features_range: dict[str, list[float]] | None = None,
        absolute: bool = False,
        order: str = "sorted",
        normalize: bool = True,
        clip: bool = True,
        see_behind: bool = False,
        observe_intentions: bool = False,
        include_obstacles: bool = True,
        **kwargs,
    ) -> None:
        super().__init__(
            env,
            features=features,
            vehicles_count=vehicles_count,
            features_range=features_range,
            absolute=absolute,
            order=order,
            normalize=normalize,
            clip=clip,
            see_behind=see_behind,
            observe_intentions=observe_intentions,
            include_obstacles=include_obstacles,
            **kwargs,
        )
        self.features = list(self.features)
        self._validate()
        self._col = {f: i for i, f in enumerate(self.features)}
        self._dtype = self.space().dtype

    # ------------------------------------------------------------------ config
    def _validate(self) -> None:
        unknown = [f for f in self.features if f not in KINEMATIC_FEATURES]
        if unknown:
            raise ValueError(
                f"observation.features: unknown feature(s) {unknown}; "
                f"valid features are {list(KINEMATIC_FEATURES)}"
            )
        if len(set(self.features)) != len(self.features):
            raise ValueError(
                f"observation.features: duplicated feature names in {self.features}"
            )
        vc = self.vehicles_count
        if isinstance(vc, bool) or not isinstance(vc, (int, np.integer)) or vc < 1:
            raise ValueError(
                f"observation.vehicles_count: must be an integer >= 1, got {vc!r}"
            )
        self.vehicles_count = int(vc)
        if self.order not in _ORDERS:
            raise ValueError(
                f"observation.order: must be one of {list(_ORDERS)}, got {self.order!r}"
            )
        if self.features_range:
            if not isinstance(self.features_range, Mapping):
                raise ValueError(
                    "observation.features_range: must be a dict mapping a feature "
                    f"name to [min, max], got {type(self.features_range).__name__}"
                )
            for key, rng in self.features_range.items():
                ok = (
                    isinstance(rng, Sequence | np.ndarray)
                    and not isinstance(rng, str)
                    and len(rng) == 2
                )
                if ok:
                    try:
                        lo, hi = float(rng[0]), float(rng[1])
                    except (TypeError, ValueError):
                        ok = False
                if not ok:
                    raise ValueError(
                        f"observation.features_range.{key}: must be [min, max], "
                        f"got {rng!r}"
                    )
                if not (np.isfinite(lo) and np.isfinite(hi)) or lo == hi:
                    raise ValueError(
                        f"observation.features_range.{key}: min and max must be "
                        f"finite and distinct, got {rng!r}"
                    )

    def _default_features_range(self) -> dict[str, list[float]]:
        side_lanes = self.env.road.network.all_side_lanes(
            self.observer_vehicle.lane_index
        )
        return {
            "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
            "y": [
                -AbstractLane.DEFAULT_WIDTH * len(side_lanes),
                AbstractLane.DEFAULT_WIDTH * len(side_lanes),
            ],
            "vx": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
            "vy": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
        }

    # ----------------------------------------------------------------- observe
    def _fill(self, rows: np.ndarray, objs: list, origin_is_ego: bool) -> None:
        """Write the feature rows of ``objs`` (ego first) into ``rows``."""
        col = self._col
        n = len(objs)
        kinds = [_kind(o) for o in objs]
        is_vehicle = np.fromiter((k == _KIND_VEHICLE for k in kinds), bool, n)
        all_vehicles = bool(is_vehicle.all())

        if "presence" in col:
            rows[:, col["presence"]] = 1.0
        need_heading = any(
            f in col for f in ("vx", "vy", "heading", "cos_h", "sin_h")
        )
        if need_heading:
            heading = np.fromiter((o.heading for o in objs), np.float64, n)
            cos_h, sin_h = np.cos(heading), np.sin(heading)
        if "x" in col or "y" in col:
            pos = np.array([o.position for o in objs], dtype=np.float64)
            if origin_is_ego:
                pos[1:] -= pos[0]
            if "x" in col:
                rows[:, col["x"]] = pos[:, 0]
            if "y" in col:
                rows[:, col["y"]] = pos[:, 1]
        if "vx" in col or "vy" in col:
            speed = np.fromiter((o.speed for o in objs), np.float64, n)
            vx, vy = speed * cos_h, speed * sin_h
            if not all_vehicles:
                vx[~is_vehicle] = 0.0
                vy[~is_vehicle] = 0.0
            if origin_is_ego:
                vx[1:] -= vx[0]
                vy[1:] -= vy[0]
            if "vx" in col:
                rows[:, col["vx"]] = vx
            if "vy" in col:
                rows[:, col["vy"]] = vy
        if "heading" in col:
            rows[:, col["heading"]] = np.where(is_vehicle, heading, np.nan)
        if "cos_h" in col:
            rows[:, col["cos_h"]] = cos_h
        if "sin_h" in col:
            rows[:, col["sin_h"]] = sin_h
        if "cos_d" in col or "sin_d" in col:
            dest = np.zeros((n, 2))
            # the ego row (index 0) always observes its intentions, as in stock
            for i, o in enumerate(objs):
                if kinds[i] == _KIND_VEHICLE and (i == 0 or self.observe_intentions):
                    dest[i] = o.destination_direction
            if "cos_d" in col:
                rows[:, col["cos_d"]] = dest[:, 0]
            if "sin_d" in col:
                rows[:, col["sin_d"]] = dest[:, 1]
        if "long_off" in col or "lat_off" in col or "ang_off" in col:
            off = np.full((n, 3), np.nan)
            for i, o in enumerate(objs):
                if kinds[i] == _KIND_VEHICLE:
                    off[i] = o.lane_offset
            for j, f in enumerate(("long_off", "lat_off", "ang_off")):
                if f in col:
                    rows[:, col[f]] = off[:, j]
        if _KIND_CUSTOM in kinds:  # objects with their own to_dict: ask them
            origin = self.observer_vehicle if origin_is_ego else None
            for i, o in enumerate(objs):
                if kinds[i] != _KIND_CUSTOM:
                    continue
                if i == 0:
                    d = o.to_dict()
                else:
                    d = o.to_dict(origin, observe_intentions=self.observe_intentions)
                for f, j in col.items():
                    rows[i, j] = d.get(f, np.nan)

    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape)
        ego = self.observer_vehicle
        close = self.env.road.close_objects_to(
            ego,
            self.env.PERCEPTION_DISTANCE,
            count=self.vehicles_count - 1,
            see_behind=self.see_behind,
            sort=self.order == "sorted",
            vehicles_only=not self.include_obstacles,
        )
        objs = [ego, *close[-self.vehicles_count + 1 :]] if close else [ego]
        n = len(objs)
        obs = np.zeros((max(self.vehicles_count, n), len(self.features)))
        rows = obs[:n]
        self._fill(rows, objs, origin_is_ego=not self.absolute)

        if self.normalize:
            if not self.features_range:
                self.features_range = self._default_features_range()
            normalize_features(rows, self._col, self.features_range, self.clip)
        if self.order == "shuffled":
            self.env.np_random.shuffle(obs[1:])
        return obs.astype(self._dtype)


def normalize_features(rows: np.ndarray, col: dict, features_range: dict, clip: bool) -> None:
    """Map each ranged feature column (last axis of ``rows``, ``col[feature]``) from its
    ``features_range`` onto [-1, 1], in place, clipped if ``clip``: the expression of
    ``highway_env.utils.lmap(v, f_range, [-1, 1])``, elementwise, so any leading batch dims give the
    rows' values exactly (the batched simulator normalizes all episodes' rows at once)."""
    norm = [(col[f], r[0], r[1]) for f, r in features_range.items() if f in col]
    if norm:
        idx, lo, hi = (np.array(c) for c in zip(*norm))
        lo, hi = lo.astype(np.float64), hi.astype(np.float64)
        v = -1 + (rows[..., idx] - lo) * (1 - -1) / (hi - lo)
        if clip:
            v = np.clip(v, -1, 1)
        rows[..., idx] = v


class MergeKinematicObservation(FastKinematicObservation):
    """``FastKinematics`` rows plus one merge-context row (``dsmop/MergeRamp-v1``).

    The Kinematics rows alone do not carry what the merge decision needs: the ego row is in absolute
    coordinates, so its ``x`` saturates at the end of the normalization range, long before the dead
    end, and the MDP target speed (what IDLE holds) is hidden state.  The last row is::

        [1, dead-end distance, lane, time left, target speed]

    * dead-end distance: ``(x_end - x) / x_end`` clipped to [-1, 1], ``x_end`` the x of the
      acceleration lane's end (the obstacle);
    * lane: 1 on the on-ramp, 0.5 on the acceleration lane, 0 on the main road;
    * time left: ``1 - t / time_limit`` in [0, 1];
    * target speed: the ego's MDP target speed (its speed for continuous actions) / ``v_max``, in [0, 1].

    Needs at least 5 features (the context row fills the first 5 columns, the rest are 0).
    """

    CONTEXT = ("presence", "dead_end_distance", "lane", "time_left", "target_speed")

    def _validate(self) -> None:
        super()._validate()
        if len(self.features) < len(self.CONTEXT):
            raise ValueError(
                f"observation.features: {MERGE_KINEMATICS} needs at least {len(self.CONTEXT)} features "
                f"for its context row, got {self.features}"
            )

    def space(self):
        from gymnasium import spaces

        return spaces.Box(
            shape=(self.vehicles_count + 1, len(self.features)), low=-np.inf, high=np.inf, dtype=np.float32
        )

    def context_row(self) -> np.ndarray:
        env, ego = self.env, self.observer_vehicle
        row = np.zeros(len(self.features))
        x_end = float(env.road.network.get_lane(ACCEL_LANE).end[0])
        lane = ego.lane_index
        config = env.config
        target = getattr(ego, "target_speed", ego.speed)
        row[0] = 1.0
        row[1] = np.clip((x_end - float(ego.position[0])) / x_end, -1.0, 1.0)
        row[2] = 1.0 if lane[:2] in RAMP_EDGES else 0.5 if lane == ACCEL_LANE else 0.0
        row[3] = np.clip(1.0 - float(env.time) / float(config["time_limit"]), 0.0, 1.0)
        row[4] = np.clip(float(target) / float(config["v_max"]), 0.0, 1.0)
        return row

    def observe(self) -> np.ndarray:
        if not self.env.road:
            return np.zeros(self.space().shape)
        rows = super().observe()
        return np.concatenate([rows, self.context_row()[None].astype(rows.dtype)], axis=0)


def make_observation(env, config: dict) -> Any:
    """Build an observation from an env ``observation`` config dict.

    ``config["type"] == "FastKinematics"`` gives a :class:`FastKinematicObservation`
    (unknown keys are rejected); any other type is delegated to highway-env's
    ``observation_factory``.
    """
    valid = [FAST_KINEMATICS, MERGE_KINEMATICS, *STOCK_OBSERVATION_TYPES]
    if not isinstance(config, Mapping):
        raise ValueError(
            f"observation: must be a dict with a 'type' key, got {type(config).__name__}"
        )
    if "type" not in config:
        raise ValueError(f"observation.type: missing; valid types are {valid}")
    obs_type = config["type"]
    if obs_type in (FAST_KINEMATICS, MERGE_KINEMATICS):
        kwargs = {k: v for k, v in config.items() if k != "type"}
        allowed = set(_FAST_KWARGS)
        unknown = sorted(set(kwargs) - allowed)
        if unknown:
            raise ValueError(
                f"observation.{unknown[0]}: unknown option(s) {unknown} for type "
                f"{obs_type!r}; valid options are {sorted(allowed)}"
            )
        cls = FastKinematicObservation if obs_type == FAST_KINEMATICS else MergeKinematicObservation
        return cls(env, **kwargs)
    try:
        return observation_factory(env, dict(config))
    except ValueError as err:
        if str(err) != "Unknown observation type":
            raise
        raise ValueError(
            f"observation.type: unknown observation type {obs_type!r}; "
            f"valid types are {valid}"
        ) from err


_FAST_KWARGS = (
    "features",
    "vehicles_count",
    "features_range",
    "absolute",
    "order",
    "normalize",
    "clip",
    "see_behind",
    "observe_intentions",
    "include_obstacles",
)
