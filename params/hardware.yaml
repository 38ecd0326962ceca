# The robot link: MAVLink 2 (common dialect) between hardware_bridge_node and the robot's
# microcontroller, or the robot emulator (`flapping-flight emulate-robot`) standing in for it.
# ROS 2 parameter-file form; sim_node/link/params.py reads it for the offline tools and tests.
# SI units. Message mapping and field scales: sim_node/link/protocol.py (copied in the README).
# The command scale on the wire is not set here: it is derived from params/sim.yaml
# sim.command (center = midpoint, full scale = half-width of each channel's bounds).
/**:
  ros__parameters:
    link:
      schema_version: 1
      robot_system_id: 1            # MAVLink system id of the robot (one vehicle: 1)
      robot_component_id: 1         # MAV_COMP_ID_AUTOPILOT1, the flight microcontroller
      bridge_system_id: 1           # the bridge is the vehicle's companion: same system
      bridge_component_id: 191      # MAV_COMP_ID_ONBOARD_COMPUTER
      heartbeat_period: 0.2         # s, both ends (MAVLink heartbeat protocol: 1-10 Hz)

hardware_bridge_node:
  ros__parameters:
    bridge:
      url: udp://127.0.0.1:14560    # robot link; serial:///dev/ttyUSB0?baud=2000000 on a UART
      # Loss: no frame for link_timeout. Under the robot's 50 ms watchdog, so the stack fails
      # safe about when the robot cuts its motors; 2x the MARG imu_timeout, so a host stall of
      # a few tens of ms (measured here: up to 35 ms on a loaded 2-core machine) is no loss.
      link_timeout: 0.04            # s, 40 IMU periods
      max_command_age: 0.02         # s, wingbeat_cmd stamp older than 10 command periods: rejected
      clock_drift_tolerance: 1.0e-3 # s/s, IMU stamp offset creep; 10x a +-100 ppm crystal pair
      # A robot clock step: 50 arrivals in a row (50 ms at 1 kHz, longer than any host stall's
      # burst seen here) all over 5 ms later than the offset; the arrival jitter is 0.1-2 ms.
      clock_step: 5.0e-3            # s
      clock_step_samples: 50        # samples
      ack_timeout: 0.03             # s, arm/disarm ACK wait (blocks commands): < 50 ms watchdog
      diagnostics_period: 1.0       # s, link health on /diagnostics (ARCHITECTURE.md 3: 1 Hz)

robot_emulator:
  ros__parameters:
    firmware:
      watchdog_timeout: 0.05        # s, motors cut without commands (issue 8 default: 50 ms)
      max_command_age: 0.02         # s, 10 command periods of lateness before a command is dropped
      clock_drift_tolerance: 1.0e-3 # s/s, 10x a +-100 ppm crystal pair; see firmware.py
      echo_period: 0.01             # s, 100 Hz command echo for the round-trip time
    emulator:
      url: udpin://127.0.0.1:14560  # serves the bridge's default url; pty:// for a serial pair
      seed: 0                       # plant seed (dynamics randomization and sensor noise)
      # A host stall of the emulator's process is caught up tick by tick, the robot flying on
      # its last command meanwhile, as a real robot flies on while its ground station stalls;
      # its clock stays on the wall clock. Only a stall past 2x the watchdog (which has cut the
      # motors by then) is given up (a slip). At 0.02 s the 20-30 ms VM stalls seen here
      # slipped the robot clock: the bridge took 50 samples to re-anchor its IMU stamps, and
      # the commands stamped from them were rejected as stale until the watchdog cut.
      max_lag: 0.1                  # s, lag behind the wall clock caught up before time is given up
