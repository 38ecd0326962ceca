"""References for the 500 Hz controller: setpoint filters, mission sequencer and trajectories.

Pure code (no rclpy, no files, no clock): every generator takes absolute times ``t`` [s] and a
frozen config from `flapping_flight.reference.params`, and returns `Reference` records
(position, velocity, acceleration and jerk in W, heading and heading rate).
"""

from flapping_flight.reference.altitude import AltitudeStepFilter
from flapping_flight.reference.base import Reference, ReferenceSource
from flapping_flight.reference.figure8 import Figure8
from flapping_flight.reference.params import (AltitudeStepConfig, Figure8Config, ReferenceConfig,
                                              SequencerConfig, WaypointConfig)
from flapping_flight.reference.sequencer import Phase, Sequencer
from flapping_flight.reference.waypoint import settling_constant, WaypointFilter

__all__ = [
    'AltitudeStepConfig', 'AltitudeStepFilter', 'Figure8', 'Figure8Config', 'Phase', 'Reference',
    'ReferenceConfig', 'ReferenceSource', 'Sequencer', 'SequencerConfig', 'WaypointConfig',
    'WaypointFilter', 'settling_constant',
]
