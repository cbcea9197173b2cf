"""BSR surge/yaw model: parameters, dynamics, linearization and identification (ROS-free)."""

from .config import ConfigError, Param, load_ros_params, validate
from .dynamics import ModelDivergence, f, integrate, rk4_step
from .params import Envelope, ModelParams

__all__ = [
    "ConfigError",
    "Envelope",
    "ModelDivergence",
    "ModelParams",
    "Param",
    "f",
    "integrate",
    "load_ros_params",
    "rk4_step",
    "validate",
]
