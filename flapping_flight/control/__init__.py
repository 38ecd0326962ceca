"""The 500 Hz controller: adaptive robust control law and the supervisor around it.

Pure code (no rclpy, no files, no clock in `arc` and `supervisor`): `Arc` is the law of
MODEL.md 8, `Supervisor` the modes, references and failsafes the controller node runs, and
`params` builds their frozen configs from the ``controller`` section of stack.yaml.
"""

from flapping_flight.control.arc import Arc, TELEMETRY_LABELS as ARC_TELEMETRY_LABELS
from flapping_flight.control.inputs import Estimate, Residual
from flapping_flight.control.params import (ArcConfig, controller_params, ControllerParams,
                                            derive_gains, load_controller_params,
                                            SupervisorConfig)
from flapping_flight.control.supervisor import (Event, Mode, MOTORS_OFF, Supervisor,
                                                TELEMETRY_LABELS)

__all__ = [
    'ARC_TELEMETRY_LABELS', 'Arc', 'ArcConfig', 'ControllerParams', 'Estimate', 'Event', 'Mode',
    'MOTORS_OFF', 'Residual', 'Supervisor', 'SupervisorConfig', 'TELEMETRY_LABELS',
    'controller_params', 'derive_gains', 'load_controller_params',
]
