# The node graph that flies the robot (ARCHITECTURE.md 1, issue 8): hardware_bridge_node swaps in
# for sim_node with the same topics; the flight stack is unchanged. Read by
# `flapping-flight launch hardware` (flapping_flight/bringup.py) and launch/hardware.launch.py.
# Keys: see graph_sim.yaml. Wall time everywhere (no /clock). Motion capture comes from an
# external mocap driver's PoseStamped topic: remap it onto mocap/pose at launch, for example
# `--remap position_fusion_node:mocap/pose:=/vrpn_mocap/bird/pose` (the node's topic := the driver's).
schema_version: 1
graph: hardware
shutdown:
  sigint_timeout: 5.0        # s wall, SIGINT to SIGTERM (the recorder closes its bag; launch's 5 s)
  sigterm_timeout: 3.0       # s wall, SIGTERM to SIGKILL
options:
  bag:
    recorder_node: recorder.output
nodes:
  - name: recorder_node
    executable: recorder_node
    params: [recorder.yaml]
    parameters: {use_sim_time: false}
    enabled_by: record
    required: false           # a failed bag must not end a flight; its failure is reported
    nice: 10                  # yields the CPU to the flight; drops are counted and reported
  - name: hardware_bridge_node
    executable: hardware_bridge_node
    params: [hardware.yaml]
    parameters: {use_sim_time: false}
    required: true            # the robot's firmware cuts the motors when commands stop
    rt_priority: 5            # the robot emulator runs at 10 (test/, bench/link.py)
  - name: marg_fusion_node
    executable: marg_fusion_node
    process: flight_stack
    params: [stack.yaml]
    parameters: {use_sim_time: false}
    required: true
    rt_priority: 5
  - name: position_fusion_node
    executable: position_fusion_node
    process: flight_stack
    params: [stack.yaml]
    parameters: {use_sim_time: false}
    required: true
    rt_priority: 5
  - name: controller_node
    executable: controller_node
    process: flight_stack
    params: [stack.yaml]
    # Never hold a command back for a late policy residual: the robot's watchdog cuts the
    # motors 50 ms after the last command, and the controller flies its own law without it.
    parameters: {use_sim_time: false, node.residual_wait: 0.0}
    required: true
    rt_priority: 5
  - name: policy_node
    executable: policy_node
    process: flight_stack
    params: [policy.yaml]
    parameters: {use_sim_time: false}
    # Not required: the controller drops a stale residual and flies on the nominal law.
    required: false
    rt_priority: 5
