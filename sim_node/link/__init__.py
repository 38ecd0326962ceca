"""The robot link: MAVLink 2 protocol, transports, the firmware contract and the robot emulator.

`protocol`, `firmware` and `transport` import no rclpy; `emulator` is the real-time loop that
runs the plant behind the link. The bridge node (`sim_node.nodes`) is the ROS side.
"""
