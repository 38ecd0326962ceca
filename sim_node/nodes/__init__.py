"""rclpy shells of the plant side: the simulator node and the hardware bridge."""
