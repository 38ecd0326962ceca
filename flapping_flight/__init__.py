"""flapping_flight: onboard flight stack of the 12 g flapping-wing robot (pure cores + rclpy shells)."""

__version__ = '0.1.0'
