"""TorchRL transforms for the merge-ramp environment."""
from dsmop_torchrl.transforms.info_reader import MERGE_INFO_DTYPES, ScalarInfoReader
from dsmop_torchrl.transforms.multi_objective import MultiObjectiveReward

__all__ = ["MERGE_INFO_DTYPES", "MultiObjectiveReward", "ScalarInfoReader"]
