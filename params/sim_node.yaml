# Shell settings of sim_node that do not change what is simulated, kept out of sim.yaml so that
# the params hash the policy weights record (policy/weights.py: vehicle, sim, stack, analysis)
# stays that of the simulation the weights were trained in. ROS 2 parameter-file form, merged
# into sim_node's `node.*` parameters (sim_node/nodes/sim_node.py).
sim_node:
  ros__parameters:
    node:
      schema_version: 1
      lockstep_max_rtf: 0.0       # lockstep at most this many sim s per wall s (0: as fast as it goes)
      # Real time: when a tick of this process starts this far behind the wall clock (a stall),
      # the plant slips (sim time pauses, counted as `slips`) instead of catching up in a burst
      # whose ticks the stack has had no time to answer (half a tick: a tick this late leaves
      # the stack 1.5 periods minus the plant's own work to answer, measured 0.4-0.8 ms).
      realtime_max_lag: 0.001     # s
      # Recorded graphs: the plant starts only once this node subscribes imu/data_raw and
      # wingbeat_cmd, so that the bag holds the flight from its first tick (graph_sim.yaml's
      # `recording` section sets recorder_node); '' starts without waiting. After recorder_wait
      # it starts anyway, warned.
      await_recorder: ''
      recorder_wait: 10.0         # s wall
      # ...and then this much more: the controller's publisher matches the recorder in its own
      # process's discovery, after this node has seen the recorder's subscription.
      recorder_settle: 0.5        # s wall
