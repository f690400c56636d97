"""``MergeRampEnv.step`` split around the simulation frames, for the batched simulator.

``before_frames`` is ``MergeRampEnv._begin_step`` (what ``step`` does before ``_simulate``) plus
``_simulate``'s first-frame meta-action; ``after_frames`` is the rest of ``_simulate`` and
``MergeRampEnv._end_step``.  So every env-level rule (zone, prohibited maneuver, observation, info,
reward, termination) is the env's own code.  ``tests/test_batched_sim.py`` checks the result against ``env.step``.
"""
from __future__ import annotations

import numpy as np


def before_frames(env, action, frames: int) -> tuple:
    applied, context = env._begin_step(action)
    # _simulate: the meta-action is forwarded at the first frame of a decision step
    if env.steps % frames != 0:
        raise RuntimeError("the batched simulator needs env.steps to be a multiple of the frames per step")
    env._frame_accel, env._frame_steer = [], []
    if applied is not None and not env.config["manual_control"]:
        meta_act(env.vehicle, env.action_type.actions[int(applied)])
    return context


def meta_act(v, name: str) -> None:
    """``DiscreteMetaAction.act`` -> ``MDPVehicle.act(name)``: its effect on the targets only.

    Stock then also computes the low-level controls and stores them in ``v.action``; the frame's
    ``road.act()`` recomputes and overwrites them before they are used, so they are skipped here.
    """
    if name == "FASTER" or name == "SLOWER":  # MDPVehicle.act
        index = v.speed_to_index(v.speed) + (1 if name == "FASTER" else -1)
        v.speed_index = int(np.clip(index, 0, v.target_speeds.size - 1))
        v.target_speed = v.index_to_speed(v.speed_index)
        v.follow_road()  # ControlledVehicle.act(None)
        return
    v.follow_road()  # ControlledVehicle.act(name)
    if name == "LANE_RIGHT" or name == "LANE_LEFT":
        _from, _to, _id = v.target_lane_index
        network = v.road.network
        target = (_from, _to, np.clip(_id + (1 if name == "LANE_RIGHT" else -1), 0, len(network.graph[_from][_to]) - 1))
        if network.get_lane(target).is_reachable_from(v.position):
            v.target_lane_index = target


def after_frames(env, action, context: tuple, frames: int, obs=None) -> tuple:
    """``obs``: the observation computed by ``batched_sim.observe`` (None: the env's own observe())."""
    env.steps += frames
    env.enable_auto_render = False
    return env._end_step(action, context, obs)
