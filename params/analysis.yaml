# Flight analysis (`flapping-flight analyze`, flapping_flight/bag/analysis.py) and the escape
# maneuver's definitions (flapping_flight/escape.py). ROS 2 parameter-file form, read offline with
# flapping_flight.config. SI units; angles in rad (degrees in the comments).
#
# Note: the `escape` section is the one home of issue 6's completion / success / settle
# thresholds. params/policy.yaml (training and evaluation of the residual policy) belongs to the
# policy and should read these through flapping_flight.escape.load_escape_config rather than
# repeat them. The wingbeat frequency of "wingbeats = (t_c - t0) f" is not written here: it is
# vehicle.yaml vehicle.drive.frequency, injected by the loader.
/**:
  ros__parameters:
    escape:
      schema_version: 1
      # Completion (issue 6): the first time t_c after the trigger t0 with all three, on the true
      # state. Distance and speed are along the maneuver axis (world x in the paper's task).
      completion_distance: 0.05           # m, |x - x_T| (issue 6)
      completion_speed: 1.0               # m/s, |x_dot| (issue 6; MODEL.md 9.3)
      completion_heading: 0.785398163397448   # rad (45 deg) from the target heading (issue 6)
      # Success (issue 6): completion within success_time of t0, then for hold_time within
      # hold_distance of p_T (3-D) and hold_heading of the target heading, no ground contact.
      success_time: 2.0                   # s (issue 6: the 2 s episode)
      hold_time: 1.0                      # s (issue 6)
      hold_distance: 0.07                 # m (issue 6)
      hold_heading: 0.523598775598299     # rad (30 deg) (issue 6)
      # Settling (issue 6): the first time after which the robot stays within settle_distance of
      # p_T and settle_heading of the target heading up to t0 + settle_window.
      settle_distance: 0.035              # m (issue 6)
      settle_heading: 0.261799387799230   # rad (15 deg) (issue 6)
      settle_window: 3.0                  # s after t0; success_time + hold_time (ours)
      # A bag has no contact flag: the robot counts as touching the floor when its CoM is below
      # this height (resting on the floor the sim's CoM sits at 14.1 mm; floor z = 0, sim.yaml).
      ground_contact_height: 0.02         # m, W z (ours)
    analysis:
      schema_version: 1
      # Table I steady state: HOVER with the reference at rest (flapping_flight.metrics).
      steady_speed: 1.0e-3                # m/s, |v_ref| below this is "at rest" (metrics default)
      # Per-topic gaps: a step between consecutive stamps longer than this many nominal periods
      # (interfaces.py Topic.rate_hz) counts the messages missing in it (as recorder.yaml).
      gap_tolerance: 1.5                  # periods
      # Transport: a pause between receive (log) times longer than this and than gap_tolerance
      # periods counts as a stall (the graph publishes in 2 ms bursts, so shorter pauses are
      # the schedule, not a stall).
      stall_time: 0.02                    # s; 10 controller ticks (ours)
      # Maneuver triggers besides the controller's `maneuver` flag: a setpoint (or controller
      # reference) that jumps at least this far and turns at least this much in one message.
      trigger_distance: 0.1               # m (the escape jumps 0.21 m; ours)
      trigger_heading: 1.570796326794897  # rad (90 deg; the escape turns 180 deg; ours)
      # A maneuver-flag edge and a setpoint jump this close together are one trigger at the
      # earlier time (the flag follows the setpoint by a controller tick or two).
      trigger_match: 0.1                  # s (ours)
      # Plots: lines are decimated to at most this many points (the PNGs cannot show more).
      plot_points: 3000                   # points per line (ours)
      kinematics_before: 0.2              # s before t0 in the wingbeat plots (ours)
      wing_zoom_wingbeats: 6.0            # wingbeats shown in the wing stroke/rotation zoom (ours)
