"""``make_merge_env``: the ready TorchRL merge-ramp environment."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from dsmop_torchrl.envs.registry import ENV_ID, check_env_id, register_envs, resolve_density

EPISODE_KEYS = {"reward": "episode_reward", "objectives": "episode_objectives", "cost": "episode_cost"}


def make_merge_env(
    density: str | Sequence[float] = "medium",
    config: Mapping[str, Any] | None = None,
    reward: Mapping[str, Any] | None = None,
    seed: int | None = None,
    device: str = "cpu",
    render_mode: str | None = None,
    env_id: str | None = None,
    num_envs: int | None = None,
    simulator: str = "auto",
):
    """The merge-ramp scenario as a TorchRL env: GymEnv + ScalarInfoReader + MultiObjectiveReward +
    StepCounter + RewardSum over reward, objectives and cost (``episode_*`` keys).

    With ``num_envs`` it is instead the native :class:`~dsmop_torchrl.envs.batched.MergeRampBatchEnv`
    (``num_envs`` episodes stepped together, batch ``[num_envs]``, no info reader or reward transform)
    under the same ``StepCounter`` + ``RewardSum``: the same keys and values with a leading batch dim.

    Args:
        density: a ``DENSITY_LEVELS`` name or a ``(lo, hi)`` pair (``config["density_range"]`` wins).
        config: ``MergeRampEnv`` config overrides (e.g. ``{"action": {"type": "ContinuousAction"}}``).
        reward: ``MultiObjectiveReward`` keyword arguments (w_steer, lambda_c, xi, crash_penalty, ...).
        seed: seeds the env when given.
        render_mode: ``"rgb_array"`` to render frames offscreen.
        env_id: ``"dsmop/MergeRamp-v1"`` (the default: the calibrated scenario the recipes train on) or
            ``"dsmop/MergeRamp-v0"`` (the first scenario, unchanged since the first results).
        num_envs: None for the ``GymEnv`` path (batch ``[]``, rendering supported); a positive int
            for the native batched env (``render_mode`` must then be None).
        simulator: how the native batched env simulates its episodes (``MergeRampBatchEnv``): ``"auto"``
            (the batched simulator where it runs the config, else serial), ``"serial"`` or ``"batched"``;
            the episodes are the same with each.  Only with ``num_envs``.

    Picklable through ``functools.partial(make_merge_env, ...)``, so it works as a
    ``ParallelEnv``/collector ``create_env_fn`` under spawn.

    Example:
        >>> env = make_merge_env("high", seed=0)
        >>> td = env.rollout(5)
        >>> sorted(k for k in td["next"].keys() if k in ("cost", "objectives", "reward"))
        ['cost', 'objectives', 'reward']
    """
    # torch and TorchRL load on the first env made, not with the package (which spawned evaluation
    # workers import)
    from torchrl.envs import Compose, GymEnv, RewardSum, StepCounter, TransformedEnv

    from dsmop_torchrl.envs.batched import MergeRampBatchEnv
    from dsmop_torchrl.transforms import MultiObjectiveReward, ScalarInfoReader

    register_envs()  # inside spawned workers too
    env_id = check_env_id(ENV_ID if env_id is None else env_id)
    episode_sums = [StepCounter(), RewardSum(in_keys=list(EPISODE_KEYS), out_keys=list(EPISODE_KEYS.values()))]
    if num_envs is not None:
        if render_mode is not None:
            raise ValueError("render_mode needs the GymEnv path (num_envs=None); the batched env does not render")
        env = TransformedEnv(MergeRampBatchEnv(num_envs, density, config=config, reward=reward, env_id=env_id,
                                               device=device, simulator=simulator), Compose(*episode_sums))
        if seed is not None:
            env.set_seed(seed)
        return env

    if simulator != "auto":
        raise ValueError(f"simulator={simulator!r} needs num_envs (the native batched env); the GymEnv path "
                         "steps one episode with the env's own simulation")
    env_config = {"density_range": resolve_density(density)}
    env_config.update(dict(config or {}))
    base = GymEnv(env_id, config=env_config, device=device, render_mode=render_mode)
    base.set_info_dict_reader(ScalarInfoReader())
    env = TransformedEnv(base, Compose(MultiObjectiveReward(**dict(reward or {})), *episode_sums))
    if seed is not None:
        env.set_seed(seed)
    return env
