"""The Kinematics observation of every episode of a ``BatchedMergeSim`` at once.

``FastKinematicObservation.observe`` / ``MergeKinematicObservation.observe`` (``envs/observation.py``,
equal to highway-env's ``KinematicObservation``) computed for all N episodes from the simulator's
arrays: ``close_objects_to`` (distance < perception distance, ``see_behind``, obstacles only ahead,
sorted by |lane distance| with a stable sort, which is Python's ``sorted`` order, first ``count``),
the feature rows relative to the ego, the normalisation and clipping, then the context row (the env's
own ``context_row``).  Only the configurations below are computed here; for any other the env's own
``observe()`` is called (``supported``).
"""
from __future__ import annotations

import numpy as np

from dsmop_torchrl.envs.observation import MergeKinematicObservation, normalize_features

_FEATURES = frozenset(("presence", "x", "y", "vx", "vy"))


def supported(obs_type) -> bool:
    from dsmop_torchrl.envs.observation import FastKinematicObservation, MergeKinematicObservation

    return (
        type(obs_type) in (FastKinematicObservation, MergeKinematicObservation)
        and set(obs_type.features) <= _FEATURES
        and obs_type.order == "sorted"
        and not obs_type.absolute
        and int(obs_type.vehicles_count) >= 2
        and bool(obs_type.features_range)
        and isinstance(obs_type.env.PERCEPTION_DISTANCE, (int, float))
    )


def observe_all(sim, episodes: list[int]) -> dict[int, np.ndarray]:
    """Observations of the given episodes (all with a supported observation type), computed from
    the state the simulator just wrote back.  Returns ``{episode: obs}``."""
    if not episodes:
        return {}
    K = sim.K
    t = sim._table
    ep = np.array(episodes)
    g = sim.ego_slot[ep]  # (B,)
    cols = (ep * K)[:, None] + sim._arK[None, :]  # (B, K)
    s_all, _ = t.coordinates(sim.x, sim.y)
    row = sim.lane_row[g]
    S = s_all[row[:, None], cols]
    lane_dist = S - s_all[row, g][:, None]
    X, Y = sim.x[cols], sim.y[cols]
    dx = X - sim.x[g][:, None]
    dy = Y - sim.y[g][:, None]
    d2 = dx * dx + dy * dy
    out = {}
    by_config: dict[tuple, list[int]] = {}
    for b, e in enumerate(episodes):
        o = sim.envs[e].observation_type
        key = (float(sim.envs[e].PERCEPTION_DISTANCE), int(o.vehicles_count), bool(o.see_behind),
               bool(o.include_obstacles), tuple(o.features), bool(o.normalize), bool(o.clip),
               tuple((f, float(r[0]), float(r[1])) for f, r in o.features_range.items()), o._dtype)
        by_config.setdefault(key, []).append(b)
    for key, bs in by_config.items():
        distance, vc, see_behind, include_obstacles, features, normalize, clip, ranges, dtype = key
        bs = np.array(bs)
        valid = sim.valid[cols[bs]]
        is_veh = sim.is_veh[cols[bs]]
        dd = d2[bs]
        lo_b, hi_b = (distance * (1 - 1e-9)) ** 2, (distance * (1 + 1e-9)) ** 2
        close = dd < lo_b
        unsure = (dd >= lo_b) & (dd <= hi_b) & valid
        if unsure.any():  # the exact stock norm
            for b, k in zip(*np.nonzero(unsure)):
                i, gi = cols[bs[b], k], g[bs[b]]
                p = np.array([sim.x[i], sim.y[i]]) - np.array([sim.x[gi], sim.y[gi]])
                close[b, k] = np.linalg.norm(p) < distance
        ld = lane_dist[bs]
        length = sim.length[g[bs]][:, None]
        not_ego = cols[bs] != g[bs][:, None]
        ahead = -2 * length < ld
        sel = valid & close & not_ego & ((is_veh & see_behind) | ahead)
        if not include_obstacles:
            sel &= is_veh
        key_sort = np.where(sel, np.abs(ld), np.inf)
        order = np.argsort(key_sort, axis=1, kind="stable")[:, : vc - 1]  # K columns if K < vc - 1
        n_sel = np.minimum(sel.sum(axis=1), vc - 1)
        B = len(bs)
        slots = np.empty((B, vc), dtype=np.int64)
        slots[:, :] = g[bs][:, None]  # rows past the K slots (a near-empty road) pad with the ego, not present
        slots[:, 1 : 1 + order.shape[1]] = np.take_along_axis(cols[bs], order, axis=1)
        present = np.zeros((B, vc), dtype=bool)
        present[:, 0] = True
        present[:, 1:] = np.arange(vc - 1)[None, :] < n_sel[:, None]
        flat = slots.reshape(-1)
        heading = sim.heading[flat]
        cos_h, sin_h = np.cos(heading), np.sin(heading)
        speed = sim.speed[flat]
        vx = (speed * cos_h).reshape(B, vc)
        vy = (speed * sin_h).reshape(B, vc)
        veh = sim.is_veh[slots]
        vx[~veh] = 0.0
        vy[~veh] = 0.0
        vx[:, 1:] -= vx[:, :1]
        vy[:, 1:] -= vy[:, :1]
        px = sim.x[slots]
        py = sim.y[slots]
        px[:, 1:] -= px[:, :1]
        py[:, 1:] -= py[:, :1]
        F = len(features)
        rows = np.zeros((B, vc, F))
        columns = {"presence": np.ones((B, vc)), "x": px, "y": py, "vx": vx, "vy": vy}
        col = {f: j for j, f in enumerate(features)}
        for f, j in col.items():
            rows[:, :, j] = columns[f]
        if normalize:
            normalize_features(rows, col, {f: (lo, hi) for f, lo, hi in ranges}, clip)
        rows[~present] = 0.0
        rows = rows.astype(dtype)
        for b_local, b in enumerate(bs.tolist()):
            e = episodes[b]
            o = sim.envs[e].observation_type
            obs = rows[b_local]
            if type(o) is MergeKinematicObservation:
                obs = np.concatenate([obs, o.context_row()[None].astype(obs.dtype)], axis=0)
            out[e] = obs
    return out
