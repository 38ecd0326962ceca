# Shell settings of the three flight-stack nodes (their cores' settings are in stack.yaml).
# ROS 2 parameter-file form; the nodes read it for their `node.*` parameter defaults
# (flapping_flight/nodes/stack_nodes.py), and --params-file / -p override it as usual.
marg_fusion_node:
  ros__parameters:
    node:
      schema_version: 1
      diagnostics_period: 1.0       # s sim; /diagnostics at 1 Hz (ARCHITECTURE.md section 3)

position_fusion_node:
  ros__parameters:
    node:
      schema_version: 1
      diagnostics_period: 1.0       # s sim; /diagnostics at 1 Hz (ARCHITECTURE.md section 3)
      # use_sim_time: ticks wait for /clock (mocap ordering); beyond this many the oldest runs
      # anyway (counted). 50 ms: a stopped clock, not a slow one (a lockstep tick is ~2 ms).
      max_clock_hold: 25            # ticks

controller_node:
  ros__parameters:
    node:
      schema_version: 1
      diagnostics_period: 1.0       # s sim; /diagnostics at 1 Hz (ARCHITECTURE.md section 3)
      telemetry_decimation: 1       # ticks; 1 = controller/state at 500 Hz (ARCHITECTURE.md 3)
      # Lockstep: how long the controller waits for the armed policy's residual of the previous
      # tick. Four times the worst one-hop latency measured on these machines (~12 ms,
      # RCLPY_PERF.md); paid only when the policy fails. 0 = never wait (graph_hardware.yaml).
      residual_wait: 0.05           # s wall
