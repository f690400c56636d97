"""``MergeRampBatchEnv``: the merge ramp as a native TorchRL ``EnvBase`` holding N episodes.

The default training path (``collector.envs_per_worker``).  Against ``make_merge_env``'s
``GymEnv`` + ``ScalarInfoReader`` + ``MultiObjectiveReward`` it saves the per-step work that does not
scale with the simulation:

- one policy call per step for N episodes (the batch is ``[N]``), and one TensorDict per step
  instead of one per episode;
- no per-step info dict -> TensorDict conversion per key and per episode: the info values of all
  N episodes go into one tensor per key;
- the objectives, cost and utility are computed once for the ``[N]`` batch, by the same function
  as the transform (``MultiObjectiveReward.step_rewards``, Eq. 11-14 in ``dsmop_torchrl.rewards``).

The episodes are the same: each sub-env is the gymnasium env ``GymEnv`` would wrap, stepped with the
same actions, and the keys, specs, dtypes and values are those of ``make_merge_env`` with a leading
batch dim (``tests/test_batched_env.py`` checks whole collections bit for bit).  Seeding follows
``SerialEnv``: sub-env i is seeded with the i-th seed of ``seed_generator``'s chain, so
``num_envs=1`` is ``make_merge_env``'s env exactly.

``simulator`` picks how the N episodes are simulated: ``"serial"`` steps the sub-envs one after
another (``env.step``); ``"batched"`` advances all N episodes' frames together with
:class:`~dsmop_torchrl.envs.batched_sim.BatchedMergeSim` (the vehicles of all episodes in one set of
numpy arrays, issue 12), which reproduces the stock simulation exactly and gives the same rollouts
bit for bit (``tests/test_batched_sim.py``, ``tests/test_batched_env.py``); it supports the discrete
meta-actions only and refuses other configurations with a ValueError naming the key.  ``"auto"`` (the
default) is ``"batched"`` where it is supported and ``"serial"`` otherwise; the resolved name is
``env.simulator``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from operator import itemgetter
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase
from torchrl._utils import seed_generator

from dsmop_torchrl.envs.registry import ENV_ID, check_env_id, register_envs, resolve_density
from dsmop_torchrl.info import INFO_KEYS
from dsmop_torchrl.transforms import MultiObjectiveReward
from dsmop_torchrl.transforms.info_reader import MERGE_INFO_DTYPES

__all__ = ["MergeRampBatchEnv", "SIMULATORS"]

#: ``MergeRampBatchEnv(simulator=...)``: "auto" (BatchedMergeSim where it runs the config, else serial),
#: "serial" (the sub-envs stepped one after another), "batched" (BatchedMergeSim; refuses what it cannot run)
SIMULATORS = ("auto", "serial", "batched")


class MergeRampBatchEnv(EnvBase):
    """``num_envs`` merge-ramp episodes stepped together, batch size ``[num_envs]``.

    Keys (as ``make_merge_env`` before its ``StepCounter``/``RewardSum``, which
    :func:`~dsmop_torchrl.envs.factory.make_merge_env` adds on top when ``num_envs`` is given):
    ``observation``, every ``INFO_KEYS`` entry (the dtypes of ``ScalarInfoReader``), ``reward``
    ``[N, 1]`` (the utility), ``objectives`` ``[N, 3]``, ``cost`` ``[N, 1]``, ``done``/``terminated``/
    ``truncated`` ``[N, 1]`` and ``action`` (one-hot for the discrete meta-actions, a box for
    ``ContinuousAction``).  Partial resets (``"_reset"`` ``[N, 1]``) reset only the episodes marked.

    Args:
        num_envs: episodes stepped together (>= 1).
        density, config, env_id: as :func:`~dsmop_torchrl.envs.factory.make_merge_env`.
        reward: ``MultiObjectiveReward`` keyword arguments (validated the same way).
        simulator: ``"auto"``, ``"serial"`` or ``"batched"`` (see the module docstring).

    Example:
        >>> env = MergeRampBatchEnv(4, "high")
        >>> _ = env.set_seed(0)
        >>> td = env.rollout(3)
        >>> td["next", "objectives"].shape, td["next", "cost"].shape
        (torch.Size([4, 3, 3]), torch.Size([4, 3, 1]))
    """

    def __init__(
        self,
        num_envs: int = 1,
        density: str | Sequence[float] = "medium",
        config: Mapping[str, Any] | None = None,
        reward: Mapping[str, Any] | None = None,
        env_id: str | None = None,
        device: str = "cpu",
        simulator: str = "auto",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if simulator not in SIMULATORS:
            raise ValueError(f"simulator must be one of {list(SIMULATORS)}, got {simulator!r}")
        import gymnasium

        num_envs = int(num_envs)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        env_id = check_env_id(ENV_ID if env_id is None else env_id)
        register_envs()
        env_config = {"density_range": resolve_density(density)}
        env_config.update(dict(config or {}))
        self.env_id = env_id
        self._rewards = MultiObjectiveReward(**dict(reward or {}))  # its step_rewards, settings checked
        self._envs = [gymnasium.make(env_id, config=env_config) for _ in range(num_envs)]
        self._sim = None
        if simulator != "serial":
            from dsmop_torchrl.envs.batched_sim import BatchedMergeSim

            try:
                self._sim = BatchedMergeSim([env.unwrapped for env in self._envs])  # refuses what it cannot run
            except ValueError:
                if simulator == "batched":
                    raise
        self.simulator = "serial" if self._sim is None else "batched"
        self._info_dtypes = dict(MERGE_INFO_DTYPES)
        self._read_info = itemgetter(*INFO_KEYS)
        self._make_specs(self._envs[0])

    # ------------------------------------------------------------------------------------- specs
    def _make_specs(self, env) -> None:
        import gymnasium

        n = self.batch_size[0]
        obs_space, action_space = env.observation_space, env.action_space
        self._obs_shape = tuple(obs_space.shape)
        info = {key: Unbounded(shape=(n,), dtype=dtype, device=self.device)
                for key, dtype in self._info_dtypes.items()}
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, *self._obs_shape), dtype=torch.float32, device=self.device),
            **info, shape=(n,), device=self.device)
        if isinstance(action_space, gymnasium.spaces.Discrete):
            self._discrete = True
            self.action_spec = OneHot(int(action_space.n), shape=(n, int(action_space.n)), dtype=torch.int64,
                                      device=self.device)
        elif isinstance(action_space, gymnasium.spaces.Box):
            self._discrete = False
            self.action_spec = Bounded(
                low=torch.as_tensor(action_space.low).expand(n, *action_space.shape),
                high=torch.as_tensor(action_space.high).expand(n, *action_space.shape),
                shape=(n, *action_space.shape), dtype=torch.float32, device=self.device)
        else:
            raise TypeError(f"action space {action_space} of {self.env_id} is neither Discrete nor Box")
        self.reward_spec = Composite(
            reward=Unbounded(shape=(n, 1), dtype=torch.float32, device=self.device),
            objectives=Unbounded(shape=(n, 3), dtype=torch.float32, device=self.device),
            cost=Unbounded(shape=(n, 1), dtype=torch.float32, device=self.device),
            shape=(n,), device=self.device)
        self.done_spec = Composite(
            {key: Categorical(2, shape=(n, 1), dtype=torch.bool, device=self.device)
             for key in ("done", "terminated", "truncated")}, shape=(n,), device=self.device)

    @property
    def num_envs(self) -> int:
        return self.batch_size[0]

    # ------------------------------------------------------------------------------------- seeding
    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seeds sub-env i with the i-th seed of the chain (``SerialEnv``'s rule; a seed resets the
        env, as ``GymEnv.set_seed`` does). Returns the next seed of the chain."""
        for env in self._envs:
            env.reset(seed=seed)
            if seed is not None and not static_seed:
                seed = seed_generator(seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:  # set_seed is overridden as a whole
        raise NotImplementedError

    # ------------------------------------------------------------------------------------- reset/step
    def _info_tensors(self, rows: list) -> dict[str, torch.Tensor]:
        """One tensor per info key from per-episode tuples (``INFO_KEYS`` order)."""
        columns = list(zip(*rows))
        return {key: torch.tensor(columns[k], dtype=self._info_dtypes[key], device=self.device)
                for k, key in enumerate(INFO_KEYS)}

    def _info_row(self, info: Mapping) -> tuple:
        try:
            return self._read_info(info)
        except KeyError as err:
            raise KeyError(f"info key {err.args[0]!r} missing from the environment's info dict") from None

    def _observations(self, observations: list) -> torch.Tensor:
        return torch.from_numpy(np.stack(observations).astype(np.float32, copy=False)).to(self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        n = self.num_envs
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n).tolist()
        else:
            mask = [True] * n
        zero_obs = None
        zero_row = None
        observations, rows = [], []
        for i, env in enumerate(self._envs):
            if mask[i]:
                obs, info = env.reset(**kwargs)
                observations.append(obs)
                rows.append(self._info_row(info))
            else:  # not reset: the caller keeps this episode's entries (EnvBase's partial reset)
                if zero_obs is None:
                    zero_obs = np.zeros(self._obs_shape, dtype=np.float32)
                    zero_row = tuple(0 for _ in INFO_KEYS)
                observations.append(zero_obs)
                rows.append(zero_row)
        out = self._info_tensors(rows)
        out["observation"] = self._observations(observations)
        false = torch.zeros((n, 1), dtype=torch.bool, device=self.device)
        out.update(done=false, terminated=false.clone(), truncated=false.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        # GymEnv's read_action: the one-hot's argmax (numpy int64), or the box action as numpy
        actions = action.argmax(-1).cpu().numpy() if self._discrete else action.detach().cpu().numpy()
        observations, rows, terminated, truncated = [], [], [], []
        if self._sim is not None:
            results = self._sim.step([actions[i] for i in range(len(self._envs))])
        else:
            results = (env.step(actions[i]) for i, env in enumerate(self._envs))
        for obs, _, term, trunc, info in results:
            observations.append(obs)
            rows.append(self._info_row(info))
            terminated.append([bool(term)])
            truncated.append([bool(trunc)])
        out = self._info_tensors(rows)
        out["observation"] = self._observations(observations)
        objectives, cost, reward = self._rewards.step_rewards(out.__getitem__)
        out.update(objectives=objectives, cost=cost, reward=reward)
        terminated = torch.tensor(terminated, dtype=torch.bool, device=self.device)
        truncated = torch.tensor(truncated, dtype=torch.bool, device=self.device)
        out.update(done=terminated | truncated, terminated=terminated, truncated=truncated)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in self._envs:
            env.close()
        self._envs = []
        self._sim = None
        super().close(raise_if_closed=raise_if_closed)
