"""Merge-ramp stepping speed: stock highway-env road/observation vs FastRoad + FastKinematics.

Prints, in one run (so ratios compare numbers measured side by side on the same machine load):

1. gymnasium steps/s at each density level for
   (stock Road + stock "Kinematics"), (stock Road + "FastKinematics"), (FastRoad + "FastKinematics"),
   with ratios to the first;
2. the per-step time split of the fast configuration: simulation (road.act + road.step),
   observation, the rest of env.step (info/reward), and the TorchRL wrapping;
3. the TorchRL wrapping overhead (make_merge_env rollout vs raw gymnasium stepping);
4. 2 collector workers (MultiSyncCollector) vs 1 (Collector);
5. the effect of culling (FastRoad time_limit) in episodes where the ego stalls to the time limit.

Stepping uses uniformly random actions from a fixed seed; episodes are reset when they end and
reset time is included.  Configurations are interleaved in rounds so that a change of background
load affects them alike.

    python benchmarks/bench_env.py                 # about 2 minutes on 2 cores
    python benchmarks/bench_env.py --steps 150 --collector-frames 600   # quicker
"""
from __future__ import annotations

import argparse
import functools
import time
from contextlib import contextmanager

import numpy as np

CONFIGS = {
    "stock road + Kinematics": {"fast_simulation": False, "observation": {"type": "Kinematics"}},
    "stock road + FastKinematics": {"fast_simulation": False, "observation": {"type": "FastKinematics"}},
    "FastRoad + FastKinematics": {"fast_simulation": True, "observation": {"type": "FastKinematics"}},
}


def make_gym(density, extra):
    import gymnasium as gym

    import dsmop_torchrl  # noqa: F401  (registers dsmop/MergeRamp-v0)

    return gym.make("dsmop/MergeRamp-v0", config={"density_range": density, **extra})


class Stepper:
    """Steps one gymnasium env with seeded random actions, resetting on episode end."""

    def __init__(self, env, seed: int = 0):
        self.env = env
        self.rng = np.random.default_rng(seed)
        self.episode = seed * 1000
        self.env.reset(seed=self.episode)

    def run(self, steps: int) -> float:
        """Seconds for ``steps`` steps (resets included)."""
        n_actions = self.env.action_space.n
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = self.env.step(int(self.rng.integers(n_actions)))
            if terminated or truncated:
                self.episode += 1
                self.env.reset(seed=self.episode)
        return time.perf_counter() - start


def bench_densities(steps: int, rounds: int = 3) -> None:
    from dsmop_torchrl.envs import DENSITY_LEVELS

    print(f"\n== gymnasium steps/s ({steps} steps per configuration and density, random actions) ==")
    names = list(CONFIGS)
    print(f"{'density':<8}" + "".join(f"{name:>30}" for name in names))
    for level in ("low", "medium", "high"):
        density = DENSITY_LEVELS[level]
        steppers = {name: Stepper(make_gym(density, CONFIGS[name])) for name in names}
        seconds = dict.fromkeys(names, 0.0)
        for _ in range(rounds):
            for name in names:
                seconds[name] += steppers[name].run(steps // rounds)
        done = rounds * (steps // rounds)
        rate = {name: done / seconds[name] for name in names}
        base = rate[names[0]]
        cells = "".join(f"{rate[name]:>20.1f} ({rate[name] / base:>5.2f}x)" for name in names)
        print(f"{level:<8}{cells}")


@contextmanager
def timed_methods(timers: dict, targets: list):
    """Accumulate wall time of ``(class, method, key)`` calls in ``timers[key]``."""
    saved = []
    for cls, name, key in targets:
        original = cls.__dict__[name]
        saved.append((cls, name, original))

        def wrapper(self, *args, _original=original, _key=key, **kwargs):
            start = time.perf_counter()
            try:
                return _original(self, *args, **kwargs)
            finally:
                timers[_key] += time.perf_counter() - start

        setattr(cls, name, wrapper)
    try:
        yield timers
    finally:
        for cls, name, original in saved:
            setattr(cls, name, original)


def bench_split_and_torchrl(steps: int) -> None:
    import torch
    from tensordict import TensorDict

    from dsmop_torchrl.envs import DENSITY_LEVELS, make_merge_env
    from dsmop_torchrl.envs.fast_road import FastRoad
    from dsmop_torchrl.envs.merge_ramp import MergeRampEnv
    from dsmop_torchrl.envs.observation import FastKinematicObservation

    density = DENSITY_LEVELS["high"]
    fast = CONFIGS["FastRoad + FastKinematics"]
    targets = [
        (FastRoad, "act", "simulation"),
        (FastRoad, "step", "simulation"),
        (FastKinematicObservation, "observe", "observation"),
        (MergeRampEnv, "step", "gym step"),
        (MergeRampEnv, "reset", "reset"),
    ]
    # Raw gymnasium stepping.
    raw = Stepper(make_gym(density, fast), seed=1)
    raw.run(20)
    timers = dict.fromkeys(["simulation", "observation", "gym step", "reset"], 0.0)
    with timed_methods(timers, targets):
        raw_seconds = raw.run(steps)
    raw_split = {key: value / steps for key, value in timers.items()}

    # The TorchRL env (GymEnv + transforms), same stepping: random discrete actions.
    env = make_merge_env("high", config=fast, seed=1, env_id="dsmop/MergeRamp-v0")  # the raw env's scenario

    def policy(td: TensorDict) -> TensorDict:
        td.set("action", env.full_action_spec["action"].rand())
        return td

    torch.manual_seed(1)
    env.rollout(20, policy, break_when_any_done=False)
    timers = dict.fromkeys(["simulation", "observation", "gym step", "reset"], 0.0)
    with timed_methods(timers, targets):
        start = time.perf_counter()
        env.rollout(steps, policy, break_when_any_done=False)
        torchrl_seconds = time.perf_counter() - start
    ms = lambda seconds: 1e3 * seconds  # noqa: E731
    per_step = torchrl_seconds / steps
    gym_step = timers["gym step"] / steps
    sim = timers["simulation"] / steps
    obs = timers["observation"] / steps
    print(f"\n== per-step time split, FastRoad + FastKinematics, high density ({steps} steps) ==")
    print(f"  simulation (road.act + road.step)   {ms(sim):7.3f} ms  ({sim / per_step:5.1%})")
    print(f"  observation (FastKinematics)        {ms(obs):7.3f} ms  ({obs / per_step:5.1%})")
    reset = timers["reset"] / steps
    rest, wrapping = gym_step - sim - obs, per_step - gym_step - reset
    print(f"  rest of env.step (info, reward)     {ms(rest):7.3f} ms  ({rest / per_step:5.1%})")
    print(f"  env resets (amortized)              {ms(reset):7.3f} ms  ({reset / per_step:5.1%})")
    print(f"  TorchRL wrapping (GymEnv+transforms){ms(wrapping):7.3f} ms  ({wrapping / per_step:5.1%})")
    print(f"  total per TorchRL step              {ms(per_step):7.3f} ms")
    raw_per_step = raw_seconds / steps
    print("\n== TorchRL wrapping overhead (make_merge_env rollout vs raw gymnasium env.step) ==")
    print(f"  raw gymnasium {1 / raw_per_step:8.1f} steps/s   TorchRL {1 / per_step:8.1f} steps/s   "
          f"TorchRL time / raw time = {per_step / raw_per_step:.2f}x")
    print(f"  (raw split: simulation {ms(raw_split['simulation']):.3f} ms, observation "
          f"{ms(raw_split['observation']):.3f} ms, env.step {ms(raw_split['gym step']):.3f} ms)")


def bench_collectors(frames: int, batch: int) -> None:
    from torchrl.collectors import Collector, MultiSyncCollector

    from dsmop_torchrl.envs import make_merge_env

    create = functools.partial(make_merge_env, "high", config=CONFIGS["FastRoad + FastKinematics"], seed=3)

    def rate(collector) -> float:
        iterator = iter(collector)
        next(iterator)  # warm-up batch: worker start-up and first resets are not counted
        start = time.perf_counter()
        count = 0
        for data in iterator:
            count += data.numel()
        seconds = time.perf_counter() - start
        collector.shutdown()
        return count / seconds

    total = frames + batch
    one = rate(Collector(create, policy=None, frames_per_batch=batch, total_frames=total))
    two = rate(MultiSyncCollector([create, create], policy=None, frames_per_batch=batch, total_frames=total))
    print(f"\n== collectors ({frames} frames after a warm-up batch of {batch}, high density, random policy) ==")
    print(f"  Collector, 1 env:             {one:8.1f} frames/s")
    print(f"  MultiSyncCollector, 2 workers: {two:8.1f} frames/s   speedup {two / one:.2f}x")


def bench_culling(episodes: int) -> None:
    """Episodes in which the ego brakes to a stop on the ramp and waits for the time limit: the
    case where culling applies (vehicles that left the road far ahead of the ego)."""
    from dsmop_torchrl.envs import DENSITY_LEVELS

    config = {
        "density_range": DENSITY_LEVELS["high"], "action": {"type": "ContinuousAction"},
        "fast_simulation": True, "time_limit": 30.0,
    }
    results = {}
    for culling in (False, True):
        env = make_gym(config["density_range"], config)
        seconds = steps = 0
        culled = vehicle_steps = 0
        for episode in range(episodes):
            env.reset(seed=100 + episode)
            road = env.unwrapped.road
            if culling:
                road.time_limit = config["time_limit"]
            total = len(road.vehicles)
            start = time.perf_counter()
            while True:
                ego = env.unwrapped.vehicle
                action = np.array([-0.8 if ego.speed > 0.5 else 0.0, 0.0], dtype=np.float32)
                _, _, terminated, truncated, _ = env.step(action)
                steps += 1
                culled += len(road.culled_vehicles)
                vehicle_steps += total
                if terminated or truncated:
                    break
            seconds += time.perf_counter() - start
        results[culling] = (steps / seconds, culled / vehicle_steps)
    (off, _), (on, fraction) = results[False], results[True]
    print(f"\n== culling, {episodes} stalled-ego episodes to the 30 s time limit, high density ==")
    print(f"  FastRoad without time_limit {off:8.1f} steps/s; with time_limit {on:8.1f} steps/s "
          f"({on / off:.2f}x); {fraction:.0%} of vehicle-steps culled")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="steps per configuration and density")
    parser.add_argument("--torchrl-steps", type=int, default=600, help="steps for the split and TorchRL overhead")
    parser.add_argument("--collector-frames", type=int, default=1200, help="frames per collector measurement")
    parser.add_argument("--collector-batch", type=int, default=200, help="frames per collector batch")
    parser.add_argument("--culling-episodes", type=int, default=4)
    args = parser.parse_args()
    import os

    print(f"cpus: {os.cpu_count()}")
    bench_densities(args.steps)
    bench_split_and_torchrl(args.torchrl_steps)
    bench_collectors(args.collector_frames, args.collector_batch)
    bench_culling(args.culling_episodes)


if __name__ == "__main__":
    main()
