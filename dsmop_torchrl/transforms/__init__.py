"""TorchRL transforms: the merge ramp's objectives (MultiObjectiveReward) and any env's (EnvObjectives)."""
from dsmop_torchrl.transforms.env_objectives import EnvObjectives
from dsmop_torchrl.transforms.info_reader import MERGE_INFO_DTYPES, ScalarInfoReader
from dsmop_torchrl.transforms.multi_objective import MultiObjectiveReward

__all__ = ["MERGE_INFO_DTYPES", "EnvObjectives", "MultiObjectiveReward", "ScalarInfoReader"]
