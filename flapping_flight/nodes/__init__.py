"""rclpy shells of the flight stack: declare parameters, convert messages, call a core."""
