"""Networks: shared state encoder, multi-head value, actors, DC-JEPA action encoder and predictor."""
from dsmop_torchrl.modules.networks import (
    ActionEncoder,
    LatentPredictor,
    MultiHeadValue,
    ObservationFlatten,
    SharedStateEncoder,
    check_layer_sizes,
    make_actor,
    make_value_module,
)

__all__ = [
    "ActionEncoder",
    "LatentPredictor",
    "MultiHeadValue",
    "ObservationFlatten",
    "SharedStateEncoder",
    "check_layer_sizes",
    "make_actor",
    "make_value_module",
]
