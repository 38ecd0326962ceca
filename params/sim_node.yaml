# Shell settings of sim_node that do not change what is simulated, kept out of sim.yaml so that
# the params hash the policy weights record (policy/weights.py: vehicle, sim, stack, analysis)
# stays that of the simulation the weights were trained in. ROS 2 parameter-file form, merged
# into sim_node's `node.*` parameters (sim_node/nodes/sim_node.py).
sim_node:
  ros__parameters:
    node:
      schema_version: 1
      lockstep_max_rtf: 0.0       # lockstep at most this many sim s per wall s (0: as fast as it goes)
