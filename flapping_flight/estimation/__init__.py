"""Onboard estimators: MARG attitude fusion and delayed-mocap position fusion (pure cores).

`marg` turns gyro, accelerometer and magnetometer samples into attitude and bias-corrected rates;
`position_fusion` fuses the delayed mocap positions with the accelerometer rotated by that
attitude. Both run once per 2 ms tick. `load` builds their configs from ``params/``. Nothing here
imports rclpy or torch.
"""

from .load import (load_marg_config, load_position_config, marg_config_from,
                   position_config_from)
from .marg import AttitudeEstimate, MargConfig, MargFilter
from .position_fusion import PositionConfig, PositionEstimate, PositionFilter

__all__ = [
    'AttitudeEstimate', 'MargConfig', 'MargFilter', 'PositionConfig', 'PositionEstimate',
    'PositionFilter', 'load_marg_config', 'load_position_config', 'marg_config_from',
    'position_config_from',
]
