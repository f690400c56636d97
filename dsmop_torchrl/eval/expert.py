"""A privileged gap-acceptance expert for the merge ramp: the ceiling row of Table I.

**Privileged**: the expert reads the simulator state (every vehicle's lane, position and speed,
through ``env.unwrapped``), not the observation a learned policy gets.  It bounds what a policy
could reach on a scenario; it is not a baseline.

It drives with the env's own ``DiscreteMetaAction`` (LANE_LEFT / IDLE / FASTER / SLOWER, the MDP
target speeds of the scenario) and follows a textbook merge:

1. **Speed**: each step, the one of IDLE / FASTER / SLOWER whose resulting MDP target speed is the
   largest not above the desired speed ``v_des`` (FASTER / SLOWER step from the current *speed*,
   so each outcome is computed), never below the scenario's ``ramp_min_speed`` before the end zone,
   never gaining speed inside it, and braking (at ``brake``) to stop ``margin`` m before the dead end
   if no gap came.
2. **Target gap**: ``v_des`` brings the ego alongside the centre of the nearest gap of main lane 1
   long enough for it (``v_gap + gain * (centre - x)``), on the ramp already, bounded by the
   headway rule behind any leader.
3. **Merge**: one LANE_LEFT on the acceleration lane when the front and rear gaps (bumper to bumper)
   exceed ``min_gap + headway * v + closing * max(0, closing speed)`` -- relaxed linearly to half
   over the last ``urgent_distance`` m -- and no lane-0 vehicle is beside the slot (it could cut
   into lane 1 at the same moment).
4. **After the merge**: keep the lane, follow the leader with the headway rule, and do not race past
   a slower vehicle just ahead in the other lane (it may cut in).

The thresholds are the class's arguments; ``docs/environment.md`` gives the calibration.

Use it through the evaluation protocol like any policy factory: the protocol's ``run_episode``
binds a policy that has ``bind_env`` to the env before each episode::

    >>> from dsmop_torchrl.eval import evaluate
    >>> from dsmop_torchrl.eval.expert import GapAcceptanceExpert
    >>> r = evaluate(GapAcceptanceExpert(), env_id="dsmop/MergeRamp-v1", levels=["high"], episodes=2)
    >>> 0.0 <= r["levels"]["high"]["success_rate"] <= 1.0
    True
"""
from __future__ import annotations

import math

import numpy as np

from dsmop_torchrl.envs.geometry import ACCEL_LANE, MAIN_ROAD_EDGES, RAMP_EDGES

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)


class GapAcceptanceExpert:
    """Factory of the privileged gap-acceptance expert (a picklable zero-argument callable).

    Args:
        headway: [s] time headway kept to a leader, and required in an accepted gap.
        min_gap: [m] bumper-to-bumper standstill gap.
        closing: [s] extra gap per m/s of closing speed in gap acceptance.
        brake: [m/s^2] deceleration assumed when planning to stop before the dead end.
        margin: [m] stop this far before the obstacle.
        gain: [1/s] speed added per metre the target gap's centre is ahead of the ego.
        cut_in_window: [m] after the merge, other-lane vehicles up to this far ahead may cut in ...
        overtake_margin: [m/s] ... so the ego passes them at most this much faster.
        urgent_distance: [m] over the last ``urgent_distance`` m before the stop point the accepted
            gap shrinks linearly to half.
        cut_in: [s] no merge while a lane-0 vehicle is within ``min_gap + length + cut_in * v`` of the
            ego along x (it may change into the same slot of lane 1).
    """

    def __init__(
        self, headway: float = 1.5, min_gap: float = 4.0, closing: float = 1.5, brake: float = 3.0,
        margin: float = 8.0, gain: float = 0.3, cut_in: float = 0.5, urgent_distance: float = 40.0,
        cut_in_window: float = 30.0, overtake_margin: float = 5.0,
    ) -> None:
        for name, value in (("headway", headway), ("min_gap", min_gap), ("closing", closing),
                            ("brake", brake), ("margin", margin), ("gain", gain), ("cut_in", cut_in),
                            ("urgent_distance", urgent_distance), ("cut_in_window", cut_in_window),
                            ("overtake_margin", overtake_margin)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"GapAcceptanceExpert: {name} must be a finite number >= 0, got {value!r}")
        if brake == 0:
            raise ValueError("GapAcceptanceExpert: brake must be > 0")
        self.params = {"headway": float(headway), "min_gap": float(min_gap), "closing": float(closing),
                       "brake": float(brake), "margin": float(margin), "gain": float(gain),
                       "cut_in": float(cut_in), "urgent_distance": float(urgent_distance),
                       "cut_in_window": float(cut_in_window), "overtake_margin": float(overtake_margin)}

    def __call__(self) -> "ExpertPolicy":
        return ExpertPolicy(**self.params)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self.params.items())
        return f"GapAcceptanceExpert({args})"


class ExpertPolicy:
    """The expert's policy: ``bind_env(env)`` once per episode, then ``policy(obs) -> action``."""

    privileged = True

    def __init__(self, headway: float, min_gap: float, closing: float, brake: float, margin: float,
                 gain: float, cut_in: float, urgent_distance: float, cut_in_window: float,
                 overtake_margin: float) -> None:
        self.headway, self.min_gap, self.closing = headway, min_gap, closing
        self.brake, self.margin, self.gain, self.cut_in = brake, margin, gain, cut_in
        self.urgent_distance = max(urgent_distance, 1e-6)
        self.cut_in_window, self.overtake_margin = cut_in_window, overtake_margin
        self.env = None

    def bind_env(self, env) -> None:
        env = getattr(env, "unwrapped", env)
        action_type = getattr(env, "action_type", None)
        actions = getattr(action_type, "actions_indexes", None)
        if actions is None or not {"LANE_LEFT", "IDLE", "FASTER", "SLOWER"} <= set(actions):
            raise ValueError("GapAcceptanceExpert needs the merge ramp with a DiscreteMetaAction action type")
        self.env = env

    # ----------------------------------------------------------------------------- helpers
    @staticmethod
    def _bumper_gap(front, back) -> float:
        return float(front.position[0] - back.position[0]) - 0.5 * (front.LENGTH + back.LENGTH)

    def _lane_vehicles(self, lane_id: int):
        """Other vehicles on main-road lane ``lane_id`` (any edge), and those changing into it."""
        ego = self.env.vehicle
        out = []
        for v in self.env.road.vehicles:
            if v is ego:
                continue
            idx, target = v.lane_index, getattr(v, "target_lane_index", v.lane_index)
            if idx[:2] in MAIN_ROAD_EDGES and idx != ACCEL_LANE and (idx[2] == lane_id or target[2] == lane_id):
                out.append(v)
        return out

    def _leader_follower(self, vehicles):
        ego = self.env.vehicle
        x = float(ego.position[0])
        ahead = [v for v in vehicles if v.position[0] >= x]
        behind = [v for v in vehicles if v.position[0] < x]
        leader = min(ahead, key=lambda v: v.position[0]) if ahead else None
        follower = max(behind, key=lambda v: v.position[0]) if behind else None
        return leader, follower

    def _safe_speed(self, leader) -> float:
        """The largest speed keeping ``min_gap + headway * v`` to ``leader`` (inf without one)."""
        if leader is None:
            return math.inf
        gap = self._bumper_gap(leader, self.env.vehicle)
        v_lead = float(leader.speed)
        if gap <= self.min_gap:
            return 0.0
        return max(0.0, min(v_lead + (gap - self.min_gap) / max(self.headway, 1e-6) * 0.5,
                            (gap - self.min_gap) / max(self.headway, 1e-6)))

    def _gap_ok(self, leader, follower, urgency: float = 0.0) -> bool:
        """Whether the gap between ``leader`` and ``follower`` of lane 1 is acceptable now;
        ``urgency`` in [0, 1] (the dead end is near) scales the headway and closing terms down to
        half (a driver out of road takes a shorter gap rather than the dead end)."""
        ego = self.env.vehicle
        v = float(ego.speed)
        scale = 1.0 - 0.5 * urgency
        headway, closing = self.headway * scale, self.closing * scale
        # a lane-0 vehicle beside the slot may cut into lane 1 at the same moment (MOBIL): wait
        x, reach = float(ego.position[0]), self.min_gap + ego.LENGTH + self.cut_in * v * scale
        if any(abs(float(w.position[0]) - x) < reach for w in self._lane_vehicles(0)):
            return False
        if leader is not None:
            need = self.min_gap + headway * v + closing * max(0.0, v - float(leader.speed))
            if self._bumper_gap(leader, ego) < need:
                return False
        if follower is not None:
            vf = float(follower.speed)
            need = self.min_gap + headway * vf + closing * max(0.0, vf - v)
            if self._bumper_gap(ego, follower) < need:
                return False
        return True

    def _speed_action(self, v_des: float, floor: float = 0.0) -> int:
        """The one of IDLE / FASTER / SLOWER whose resulting MDP target speed is the largest in
        ``[floor, v_des]``; failing that, the smallest above ``floor``; failing that, the largest.
        FASTER / SLOWER step from the index of the *current speed*, not of the current target
        (MDPVehicle.act), so each outcome is computed, not assumed."""
        ego = self.env.vehicle
        speeds = np.asarray(ego.target_speeds, dtype=np.float64)
        i = int(ego.speed_to_index(float(ego.speed)))
        outcomes = {IDLE: float(ego.target_speed), FASTER: float(speeds[min(i + 1, speeds.size - 1)]),
                    SLOWER: float(speeds[max(i - 1, 0)])}
        order = (IDLE, FASTER, SLOWER)  # ties go to IDLE: no needless command
        inside = [a for a in order if floor - 1e-6 <= outcomes[a] <= max(v_des, floor) + 1e-6]
        if inside:
            return max(inside, key=lambda a: outcomes[a])
        above = [a for a in order if outcomes[a] >= floor - 1e-6]
        if above:
            return min(above, key=lambda a: outcomes[a])
        return max(order, key=lambda a: outcomes[a])

    def _target_gap(self, lane1):
        """The gap of main lane 1 to merge into: ``(x_centre, v_gap)`` of the nearest gap long enough
        for the ego, or None.  Gaps are between consecutive lane-1 vehicles (open at either end)."""
        ego = self.env.vehicle
        x = float(ego.position[0])
        cars = sorted(lane1, key=lambda w: w.position[0])
        best = None
        for i in range(len(cars) + 1):
            back = cars[i - 1] if i > 0 else None
            front = cars[i] if i < len(cars) else None
            v_gap = float(np.mean([w.speed for w in (back, front) if w is not None])) if (back or front) else 25.0
            need = 2 * self.min_gap + ego.LENGTH + 2 * self.headway * v_gap
            if back is not None and front is not None:
                length = self._bumper_gap(front, back)
                if length < need:
                    continue
                centre = 0.5 * (float(front.position[0]) + float(back.position[0]))
            elif front is not None:  # open behind the last car
                centre = min(x, float(front.position[0]) - front.LENGTH - 0.5 * need)
            elif back is not None:  # open ahead of the first car
                centre = max(x, float(back.position[0]) + back.LENGTH + 0.5 * need)
            else:
                centre = x
            dist = abs(centre - x)
            if best is None or dist < best[0]:
                best = (dist, centre, v_gap)
        return None if best is None else best[1:]

    def _gap_speed(self, lane1) -> float:
        """The speed that brings the ego alongside the centre of its target gap."""
        gap = self._target_gap(lane1)
        if gap is None:
            return 0.0
        centre, v_gap = gap
        return v_gap + self.gain * (centre - float(self.env.vehicle.position[0]))

    # ------------------------------------------------------------------------------ policy
    def __call__(self, obs) -> int:
        if self.env is None:
            raise RuntimeError("GapAcceptanceExpert is privileged: call bind_env(env) before the episode "
                               "(the evaluation protocol's run_episode does)")
        env, ego = self.env, self.env.vehicle
        lane = ego.lane_index
        x = float(ego.position[0])
        x_end = float(env.road.network.get_lane(ACCEL_LANE).end[0])

        if lane[:2] in MAIN_ROAD_EDGES and lane != ACCEL_LANE:  # merged: follow the leader in this lane
            leader, _ = self._leader_follower(self._lane_vehicles(lane[2]))
            v_des = min(30.0, self._safe_speed(leader))
            # a slower vehicle just ahead in the other lane may cut in (MOBIL): do not race past it
            other = [w for w in self._lane_vehicles(1 - lane[2]) if 0.0 < w.position[0] - x < self.cut_in_window]
            if other:
                v_des = min(v_des, min(float(w.speed) for w in other) + self.overtake_margin)
            return self._speed_action(v_des)

        lane1 = self._lane_vehicles(1)
        leader1, follower1 = self._leader_follower(lane1)
        if lane == ACCEL_LANE:
            if ego.target_lane_index != lane:  # merging: keep up with the target lane, behind its leader
                return self._speed_action(min(30.0, max(5.0, self._safe_speed(leader1))))
            urgency = min(1.0, max(0.0, 1.0 - (x_end - x - self.margin) / self.urgent_distance))
            if self._gap_ok(leader1, follower1, urgency):
                return LANE_LEFT
            room = x_end - self.margin - x - 0.5 * ego.LENGTH
            v_stop = math.sqrt(max(0.0, 2.0 * self.brake * room))
            v_des = min(self._gap_speed(lane1), v_stop, 30.0)
            if x_end - x <= env.config["end_zone_length"]:  # end zone: never gain speed before merging
                v_des = min(v_des, float(ego.speed))
                return self._speed_action(max(0.0, v_des))
            # before it the ramp must flow (ramp_min_speed)
            return self._speed_action(max(0.0, v_des), floor=float(env.config.get("ramp_min_speed", 0.0)))

        # on the ramp: line up with the target gap, never into a ramp leader
        ramp_leaders = [w for w in env.road.vehicles if w is not ego and w.lane_index[:2] in RAMP_EDGES
                        and w.position[0] > x]
        leader = min(ramp_leaders, key=lambda w: w.position[0]) if ramp_leaders else None
        v_des = min(self._gap_speed(lane1), self._safe_speed(leader), 30.0)
        return self._speed_action(max(0.0, v_des), floor=float(env.config.get("ramp_min_speed", 0.0)))


__all__ = ["GapAcceptanceExpert", "ExpertPolicy"]
