# Onboard flight stack: MARG attitude fusion, position fusion and the robust adaptive controller.
# ROS 2 parameter-file form; the nodes and the offline tools (flapping_flight.config) read it.
# SI units. Sources: MODEL.md sections 7 and 8 (the paper's section II as restated there).
marg_fusion_node:
  ros__parameters:
    marg:
      schema_version: 1

position_fusion_node:
  ros__parameters:
    position_fusion:
      schema_version: 1

controller_node:
  ros__parameters:
    controller:
      schema_version: 1
