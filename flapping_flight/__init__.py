"""flapping_flight: the onboard flight stack of the 12 g flapping-wing robot.

Pure algorithm cores, and thin rclpy shells around them.
"""

__version__ = '0.1.0'
