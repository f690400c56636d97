"""An info-dict reader for highway-env's Python-scalar infos.

TorchRL's ``default_info_dict_reader`` calls ``val.dtype`` on every info value and so crashes on
highway-env's ``bool``/``float`` infos (``'bool' object has no attribute 'dtype'``).  This reader
knows its keys and specs up front, converts scalars with ``torch.as_tensor`` and never runs a dummy
rollout to infer specs.
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.gym_like import BaseInfoDictReader

from dsmop_torchrl.info import INFO_KEYS

_BOOL_KEYS = ("crashed", "in_zone", "invalid_action", "offroad", "is_success")
_INT_KEYS = ("other_crashes", "n_neighbours")

#: dtype of every info key of MergeRampEnv read into the TensorDict.
MERGE_INFO_DTYPES: dict[str, torch.dtype] = {
    key: torch.bool if key in _BOOL_KEYS else torch.int64 if key in _INT_KEYS else torch.float32
    for key in INFO_KEYS
}


class ScalarInfoReader(BaseInfoDictReader):
    """Reads named scalar info values into the step TensorDict with fixed specs.

    Args:
        dtypes: mapping ``info key -> torch dtype``; defaults to every ``MergeRampEnv`` info key.

    Missing keys raise a ``KeyError`` naming the key (a silent zero would corrupt the objectives).

    Example:
        >>> from torchrl.envs import GymEnv
        >>> import dsmop_torchrl
        >>> env = GymEnv("dsmop/MergeRamp-v0")
        >>> env = env.set_info_dict_reader(ScalarInfoReader())
        >>> td = env.rand_step(env.reset())
        >>> td["next", "ego_x"].dtype
        torch.float32
    """

    def __init__(self, dtypes: Mapping[str, torch.dtype] | None = None) -> None:
        self.dtypes = dict(MERGE_INFO_DTYPES if dtypes is None else dtypes)
        self._info_spec = Composite(
            {key: Unbounded(shape=(), dtype=dtype) for key, dtype in self.dtypes.items()}, shape=()
        )

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        for key, dtype in self.dtypes.items():
            try:
                value = info_dict[key]
            except KeyError:
                raise KeyError(f"info key {key!r} missing from the environment's info dict") from None
            tensordict.set(key, torch.as_tensor(value, dtype=dtype, device=tensordict.device))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._info_spec
