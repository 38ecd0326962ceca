# Onboard flight stack: MARG attitude fusion, position fusion and the robust adaptive controller.
# ROS 2 parameter-file form; the nodes and the offline tools (flapping_flight.config) read it.
# SI units. Sources: MODEL.md sections 7 and 8 (the paper's section II as restated there).
marg_fusion_node:
  ros__parameters:
    marg:
      schema_version: 1
      # Wingbeat prefilter: a boxcar over whole wingbeat periods (1/f, f = vehicle.yaml
      # vehicle.drive.frequency), zero gain at the wingbeat and every harmonic.
      prefilter_wingbeats: 1          # wingbeats; design choice (delay 1/(2f) = 15 ms)
      declination: 0.0                # rad; world +x is magnetic north (ARCHITECTURE.md frames)
      # Mahony PI gains per channel (tilt from the accelerometer, heading from the magnetometer).
      # Tuned on the synthetic hover of test/estimation_synthetic.py (sensor model of sim.yaml).
      tilt_gain: 1.0                  # 1/s; correction bandwidth ~0.16 Hz, far below the wingbeat
      tilt_bias_gain: 0.5             # 1/s^2; PI zeta = kp / (2 sqrt(ki)) ~ 0.7
      heading_gain: 1.0               # 1/s
      heading_bias_gain: 0.5          # 1/s^2
      fast_tilt_gain: 5.0             # 1/s; fast phase (after reset, a gap or a held large error)
      fast_tilt_bias_gain: 4.0        # 1/s^2; zeta ~ 1.25, learns the per-run gyro bias in seconds
      fast_heading_gain: 5.0          # 1/s
      fast_heading_bias_gain: 4.0     # 1/s^2
      fast_duration: 5.0              # s; fast gains fade linearly into the nominal ones
      large_error_threshold: 0.35     # rad (20 deg) of tilt or heading error ...
      large_error_persistence: 0.5    # s ... held this long restarts the fast phase (not a maneuver)
      bias_freeze_error: 0.05         # rad; no bias integration above this error (anti-windup)
      gyro_bias_limit: 0.2            # rad/s; > 6 sigma of the per-run bias (sim.yaml 0.03)
      accel_gate: 0.2                 # -; |mean f| outside g (1 +- 0.2) pauses the tilt correction
      mag_min_horizontal: 0.1         # -; horizontal share of the field (Earth: ~0.38, sim.yaml)
      # Full scale of a typical MEMS MARG unit (ICM-20948: 2000 deg/s, 16 g, 4900 uT);
      # position_fusion reads accel_range from here too.
      gyro_range: 34.9                # rad/s
      accel_range: 156.9              # m/s^2
      mag_range: 4.9e-3               # T
      max_sample_gap: 0.05            # s; 50 IMU periods at 1 kHz; longer is a gap, not integrated
      imu_timeout: 0.02               # s; no IMU sample this long -> unhealthy

position_fusion_node:
  ros__parameters:
    position_fusion:
      schema_version: 1
      # Noise model (continuous time), per world axis x, y, z. The accelerometer alone gives
      # 0.5 m/s^2 at 1 kHz = 0.0158 m/s^2/sqrt(Hz) (sim.yaml); inflated for the 2 ms hold of the
      # input and the attitude error it is rotated with. Checked by NEES, test_estimation_position.
      accel_noise_density: [0.02, 0.02, 0.02]   # m/s^2/sqrt(Hz)
      bias_random_walk: [0.1, 0.1, 0.05]        # m/s^2/sqrt(s); tilt leak g*dtheta moves in x, y
      mocap_position_std: 1.0e-4      # m; VICON, MODEL.md 6.2
      initial_position_std: 0.2       # m; prior of a position given to reset
      initial_velocity_std: 0.5       # m/s
      initial_bias_std: 0.5           # m/s^2; ~3 deg of tilt error times g
      bias_limit: 3.0                 # m/s^2
      innovation_gate: 30.0           # NIS, chi-square 3 dof (p ~ 1e-6 under the model)
      max_consecutive_outliers: 20    # captures (0.1 s at 200 Hz), then re-lock onto mocap
      mocap_timeout: 0.1              # s of mocap age (25 ms latency included) -> unhealthy
      input_buffer_size: 64           # ticks; 128 ms at 500 Hz, > the 25 ms mocap latency
      max_tick_dt: 0.02               # s; a longer tick coasts (counted)
      position_bound: 20.0            # m; flight volume bound for a mocap coordinate
      quat_norm_tolerance: 0.01       # -; a fused attitude further from unit norm is rejected

controller_node:
  ros__parameters:
    controller:
      schema_version: 1
