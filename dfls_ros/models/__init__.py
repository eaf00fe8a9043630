"""Engine network models (paper section 3): RBF (with its associated Jacobian network), MLP and
Elman, a common save/load interface, data generation and training. No ROS imports."""

from dfls_ros.models.base import (
    INPUT_NAMES,
    INPUT_UNITS,
    OUTPUT_NAMES,
    OUTPUT_UNITS,
    EngineModel,
    ModelFileError,
    load_model,
    mape,
)
from dfls_ros.models.elman import ElmanModel
from dfls_ros.models.mlp import MLPModel
from dfls_ros.models.rbf import RBFModel
from dfls_ros.models.scaling import MinMaxScaler

__all__ = [
    "INPUT_NAMES",
    "INPUT_UNITS",
    "OUTPUT_NAMES",
    "OUTPUT_UNITS",
    "ElmanModel",
    "EngineModel",
    "MLPModel",
    "MinMaxScaler",
    "ModelFileError",
    "RBFModel",
    "load_model",
    "mape",
]
