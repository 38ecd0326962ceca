# The simulated node graph (ARCHITECTURE.md 1, 3): one entry per node process, read by
# `flapping-flight launch sim` (flapping_flight/bringup.py, which validates it) and by
# launch/sim.launch.py. Not a ROS parameter file: it names the parameter files each node gets.
#   name        node name (-r __node:=name); parameter files' sections are keyed by it
#   executable  console script of this package (lib/flapping_flight/<executable>)
#   params      files in params/, passed in order as --params-file
#   parameters  overrides (-p name:key:=value), checked against the keys of those files
#   remaps      topic remappings from: to (-r from:=to)
#   required    when this node exits, the launcher stops the graph and exits non-zero
#   enabled_by  the node starts only with this launcher flag (record: --record)
#   nice        niceness added to the process (0-19, default 0): the recorder yields the CPU to
#               the flight when both cores are busy (a real-time flight must not wait for its log)
#   rt_priority SCHED_FIFO priority of the process (1-99, default 0: normal scheduling) while the
#               graph runs in real time (realtime_when), as a flight computer runs its control
#               loop; where the machine refuses it, the launcher says so and runs it normally.
#               Measured (README, bench/graph.py, session 6): on 2 cores shared with an observer,
#               with the plant and the stack at normal priority 5-30 % of the real-time ticks
#               came late; at SCHED_FIFO 0-0.9 %
#   process     nodes naming the same process run in one node_container process, on one
#               executor (flapping_flight/nodes/container.py); `launch --separate` ignores it.
#               The flight stack shares one: its 500 Hz messages never leave the process, which
#               is what keeps the lockstep graph above real time on 2 cores (README). One
#               process lives and dies as one: required when any of its nodes is.
schema_version: 1
graph: sim
shutdown:
  sigint_timeout: 5.0        # s wall, SIGINT to SIGTERM (the recorder closes its bag; launch's 5 s)
  sigterm_timeout: 3.0       # s wall, SIGTERM to SIGKILL
# Launcher options (--mode, --seed, --bag) and the node parameters they set.
options:
  mode:
    sim_node: node.mode
  seed:
    sim_node: node.seed
  bag:
    recorder_node: recorder.output
# The node parameter values under which this graph runs in real time: the nodes' rt_priority
# applies only then (lockstep has no deadline, and at real-time priority it would take both
# cores from everything else on the machine).
realtime_when:
  sim_node:
    node.mode: realtime
# Node parameters set while the recorder runs (--record, --bag). A lockstep graph outruns the
# wall clock (2-3x here) and a bag must not lose what it was started for: recorded, the plant
# paces itself to real time, where the recorder keeps up with margin (bench/bags.py: 7x), and
# starts once the recorder has subscribed the plant's and the stack's topics (at nice 10 it
# discovered one of them up to 2.4 s after the plant would have started, and the bag began
# without them).
recording:
  sim_node:
    node.lockstep_max_rtf: 1.0
    node.await_recorder: recorder_node
nodes:
  # First, so that it is subscribed before the plant starts (sim_node waits for the controller).
  - name: recorder_node
    executable: recorder_node
    params: [recorder.yaml]
    parameters: {use_sim_time: true}
    enabled_by: record
    required: false           # a failed bag must not end a flight; its failure is reported
    nice: 10                  # yields the CPU to the flight; drops are counted and reported
  - name: sim_node
    executable: sim_node
    params: [vehicle.yaml, sim.yaml, sim_node.yaml]
    parameters: {use_sim_time: false}   # publishes /clock
    required: true
    rt_priority: 5
  - name: marg_fusion_node
    executable: marg_fusion_node
    process: flight_stack
    params: [stack.yaml]
    parameters: {use_sim_time: true}
    required: true
    rt_priority: 5
  - name: position_fusion_node
    executable: position_fusion_node
    process: flight_stack
    params: [stack.yaml]
    parameters: {use_sim_time: true}
    required: true
    rt_priority: 5
  - name: controller_node
    executable: controller_node
    process: flight_stack
    params: [stack.yaml]
    parameters: {use_sim_time: true}
    required: true
    rt_priority: 5
  - name: policy_node
    executable: policy_node
    process: flight_stack
    params: [policy.yaml]
    parameters: {use_sim_time: true}
    # Not required: the controller drops a stale residual and flies on the nominal law.
    required: false
    rt_priority: 5
